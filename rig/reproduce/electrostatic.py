"""Electrostatic microactuator (Tee, Ge, Tay 2009): no contact, errors that decay.

The criterion the paper is about: the plate never touches an electrode (it
never comes within the insulating layer), under unknown parameters (the law's
estimates start 30 % off) and noise, while the tracking error goes to zero or
to a noise-sized band; the same law with a quadratic term instead of the
barrier does not guarantee it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rig.reproduce import Case, CaseResult, figure, format_table, save
from rig.states import FaultCode

LAYER = 0.1          # d / g0: the insulating layer, in x1 = x / g0
FINAL_TAU = 10.0     # final error: mean |e| over the last 10 tau
SETPOINTS = ("sp0.3", "sp0.6", "sp1.4", "sp1.7", "sine")
NOISE = ("noise0.005", "noise0.01")


def _case(law: str, sc: str) -> Case:
    opts = {"sense_velocity": False} if law.endswith("-of") else {}
    return Case(f"{law} {sc}", law, sc, seed=1, device_options=opts)


CASES = ([_case(law, sc) for sc in SETPOINTS + NOISE for law in ("blf-fs", "blf-of")]
         + [_case(law, "sp1.7-load") for law in ("blf-fs", "quad-fs", "blf-of", "quad-of")])


def contact(r: CaseResult) -> bool:
    return FaultCode.ELECTRODE_CONTACT in r.run.firmware.faults


def margin(r: CaseResult) -> float:
    if contact(r):
        return 0.0
    x1 = r.run.truth["x1"]
    return float(min((x1 - LAYER).min(), (2.0 - LAYER - x1).min()))


def final_error(r: CaseResult) -> float:
    if contact(r):
        return float("inf")
    res = r.run
    sel = res.t >= res.t[-1] - FINAL_TAU
    return float(np.mean(np.abs(res.monitor["z1"][sel])))


def in_barrier(r: CaseResult) -> bool:
    gains = getattr(r.run.node.controller, "gains", None)
    if gains is None or contact(r):
        return not contact(r)
    z1 = r.run.monitor["z1"]
    return bool(np.all((z1 > -(gains.ka - gains.margin)) & (z1 < gains.kb - gains.margin)))


def checks(r: dict[str, CaseResult]) -> dict[str, bool]:
    blf = [v for k, v in r.items() if k.startswith("blf")]
    return {"no contact with any barrier law, every task": all(margin(v) > 0 for v in blf),
            "error decays (final mean |e| < 5e-3) without noise":
                all(final_error(r[f"{law} {sc}"]) < 5e-3 for sc in SETPOINTS for law in ("blf-fs", "blf-of")),
            "with noise: inside the narrowed barrier":
                all(in_barrier(r[f"{law} {sc}"]) for sc in NOISE for law in ("blf-fs", "blf-of")),
            "quadratic law comes closer to an electrode than the barrier law (sp1.7-load, output feedback)":
                margin(r["quad-of sp1.7-load"]) < margin(r["blf-of sp1.7-load"])}


def table(r: dict[str, CaseResult]) -> str:
    rows = [[label, margin(v), final_error(v), "yes" if in_barrier(v) else "NO",
             "CONTACT" if contact(v) else ""] for label, v in r.items()]
    return "\n".join(["Electrostatic actuator, 100 tau per task, estimates 30 % off, through the frames",
                      format_table(["law / task", "min margin (g0)", "final |e| (x1)", "in barrier",
                                    ""], rows),
                      "margin: smallest distance to an insulating layer (d = 0.1 g0) over the run"])


def plots(r: dict[str, CaseResult], out: Path) -> list[Path]:
    fig, axes = figure(2, 3)
    for i, sc in enumerate(SETPOINTS + ("sp1.7-load",)):
        ax = axes[i // 3][i % 3]
        for law in ("blf-fs", "blf-of") + (("quad-of",) if sc == "sp1.7-load" else ()):
            res = r[f"{law} {sc}"].run
            if law == "blf-fs":
                ax.plot(res.t, res.monitor["yd"], "k:", lw=1, label="reference")
            ax.plot(res.t, res.truth["x1"], lw=0.8, label=law)
        ax.axhspan(0, LAYER, color="0.85")
        ax.axhspan(2 - LAYER, 2, color="0.85")
        ax.set_ylim(0, 2)
        ax.set_title(sc, fontsize=9)
        ax.set_xlabel("tau")
        ax.set_ylabel("x1 = x / g0")
        ax.legend(fontsize=6)
    return [save(fig, out / "electrostatic_tasks.png")]
