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

from rig.sim.lockstep import RunResult, run_lockstep
from rig.metrics import tracking_indices
from rig import registry
from rig.sim.tune import Gains, closed_loop, load_gains

GAINS_DIR = Path(__file__).with_name("gains")
"""The tuned gains the tables use: ``rig tune DEVICE --controller LAW --out GAINS_DIR/DEVICE-LAW.toml``."""


@dataclass(frozen=True)
class Case:
    """One closed-loop run of a reproduction."""

    label: str
    law: str
    scenario: str
    seed: int = 0
    duration: float | None = None  # model time; None: the scenario's
    device_options: dict = field(default_factory=dict)
    gains: dict = field(default_factory=dict)  # the law's keyword options (empty: its defaults)


@dataclass
class CaseResult:
    case: Case
    run: RunResult
    indices: dict[str, float]


def run_case(device: str, case: Case) -> CaseResult:
    if case.gains:
        res = closed_loop(device, case.law, case.gains, case.scenario, seed=case.seed,
                          duration=case.duration, device_options=case.device_options or None)
    else:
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


def tuned_gains(device: str, files: list[Path] | None = None) -> dict[str, Gains]:
    """Law -> tuned gains: the committed files in :data:`GAINS_DIR`, then ``files`` over them."""
    out = {g.controller: g for g in map(load_gains, sorted(GAINS_DIR.glob(f"{device}-*.toml")))}
    for path in files or ():
        g = load_gains(path)
        if g.device == device:
            out[g.controller] = g
    return out


def step_metrics(t: np.ndarray, y: np.ndarray, t_edge: float, t_end: float, y0: float, y1: float,
                 band: float = 0.02) -> dict[str, float]:
    """Step response of ``y`` to a step y0 -> y1 at ``t_edge``, over [t_edge, t_end).

    rise: 10 % to 90 % of the step (s); overshoot: past y1, % of the step; settling: last
    time outside +-``band`` of the step around y1, from the edge (s); steady-state error:
    mean |y - y1| over the last 10 % of the window (same unit as y).
    """
    sel = (t >= t_edge) & (t < t_end)
    tt, yy = t[sel] - t_edge, (y[sel] - y0) / (y1 - y0)  # normalised: 0 -> 1

    def above(level: float) -> float:
        return float(tt[np.argmax(yy >= level)]) if np.any(yy >= level) else float("nan")

    outside = np.abs(yy - 1.0) > band
    tail = tt >= 0.9 * tt[-1]
    return {"rise": float(above(0.9) - above(0.1)),
            "overshoot": float(max(0.0, yy.max() - 1.0) * 100.0),
            "settling": _settling(tt, outside),
            "steady_error": float(np.mean(np.abs(yy[tail] - 1.0)) * abs(y1 - y0))}


def _settling(tt: np.ndarray, outside: np.ndarray) -> float:
    if not outside.any():
        return 0.0
    last = int(np.nonzero(outside)[0][-1])
    return float(tt[last + 1]) if last + 1 < tt.size else float("nan")  # NaN: never settled


def module(device: str):
    return importlib.import_module(f"rig.sim.reproduce.{device}")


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


def plot_estimates(ax, t: np.ndarray, estimates: dict[str, np.ndarray], truths: dict[str, float],
                   title: str) -> None:
    """Each adaptive estimate over its true value against time (1: the true value)."""
    for name, est in estimates.items():
        ax.plot(t, est / truths[name], lw=0.9, label=name)
    ax.axhline(1.0, color="k", ls=":", lw=1, label="true value")
    ax.set_ylabel("estimate / true value")
    ax.set_title(title, fontsize=9)


def window_rms(t: np.ndarray, err: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """RMS of ``err`` over consecutive windows of ``width`` (time units): (window ends, RMS)."""
    edges = np.arange(t[0], t[-1], width)
    idx = np.searchsorted(t, edges)
    rms = [float(np.sqrt(np.mean(err[a:b] ** 2))) for a, b in zip(idx, np.append(idx[1:], t.size)) if b > a]
    return edges[:len(rms)] + width, np.array(rms)


def plot_errors(ax, errors: dict[str, tuple[np.ndarray, np.ndarray]], ylabel: str, title: str, *,
                window: float, styles: dict[str, str] | None = None) -> None:
    """Each estimate's error (name -> (time, error)) as its RMS per ``window``, on a log scale:
    its decay and its floor alike, without the per-tick ripple; ``styles``: a line style per name."""
    for name, (t, err) in errors.items():
        ax.plot(*window_rms(t, err, window), (styles or {}).get(name, "-"), lw=0.9, label=name)
    ax.set_yscale("log")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)


def finish_axes(axes, xlabel: str) -> None:
    """The time label and a small legend on every panel."""
    for ax in axes.ravel():
        ax.set_xlabel(xlabel)
        ax.legend(fontsize=6)


def after(res: RunResult, skip: float) -> np.ndarray:
    return res.t >= skip
