"""``rig reproduce``: the papers' results, through the rig's own frames, in lockstep.

Every case runs the device firmware and the controller node exchanging the
encoded frames (quantisation, E2E and all) on simulated time, deterministic
for its seed.  Each device module lists its cases, prints the paper's table
and draws the plots a reader of the paper would compare.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from rig.lockstep import RunResult, run_lockstep
from rig.metrics import tracking_indices
from rig import registry


@dataclass(frozen=True)
class Case:
    """One closed-loop run of a reproduction."""

    label: str
    law: str
    scenario: str
    seed: int = 0
    duration: float | None = None  # model time; None: the scenario's
    device_options: dict = field(default_factory=dict)


@dataclass
class CaseResult:
    case: Case
    run: RunResult
    indices: dict[str, float]


def run_case(device: str, case: Case) -> CaseResult:
    res = run_lockstep(device, case.law, case.scenario, seed=case.seed, duration=case.duration,
                       device_options=case.device_options or None)
    skip = registry.scenarios(device)[case.scenario].skip
    return CaseResult(case, res, tracking_indices(device, res.t, res.monitor, res.commands, skip=skip))


def run_cases(device: str, cases: list[Case],
              progress: Callable[[str], None] | None = None) -> dict[str, CaseResult]:
    out: dict[str, CaseResult] = {}
    for case in cases:
        if progress is not None:
            progress(f"{device}: {case.label}")
        out[case.label] = run_case(device, case)
    return out


def module(device: str):
    return importlib.import_module(f"rig.reproduce.{device}")


def format_table(headers: list[str], rows: list[list[object]]) -> str:
    cells = [[h for h in headers]] + [[_cell(v) for v in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    lines = ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))
             for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _cell(v: object) -> str:
    if isinstance(v, float):
        if v != v:
            return "-"
        return f"{v:.3g}" if 1e-2 <= abs(v) < 1e4 or v == 0 else f"{v:.3e}"
    return str(v)


def figure(rows: int = 1, cols: int = 1, height: float = 3.0):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(rows, cols, figsize=(5.0 * cols, height * rows), squeeze=False)
    return fig, axes


def save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt
    plt.close(fig)
    return path


def after(res: RunResult, skip: float) -> np.ndarray:
    return res.t >= skip
