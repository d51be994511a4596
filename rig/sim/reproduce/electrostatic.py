"""Electrostatic microactuator (Tee, Ge, Tay 2009): no contact, errors that decay.

The criterion the paper is about: the plate never touches an electrode (it
never comes within the insulating layer), under unknown parameters (the law's
estimates start 30 % off) and noise, while the tracking error goes to zero or
to a noise-sized band; the same law with a quadratic term instead of the
barrier does not guarantee it.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from controllers.electrostatic import B0
from firmware_sim.electrostatic.plant import Coefficients
from rig.sim.reproduce import (Case, CaseResult, figure, finish_axes, format_table, plot_errors, plot_estimates,
                           save)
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


ESTIMATES = {  # law family -> the law's estimates (monitor key -> what it estimates)
    "fs": {"theta1": "a1/beta", "theta2": "a2/beta", "theta3": "1/beta"},
    "of": {"a1_hat": "a1", "a2_hat": "a2", "beta_hat": "beta", "rho_hat": "1/beta"},
}
ADAPTATION_TASKS = ("sine", "sp1.4", "noise0.01")
WINDOW_TAU = 1.0  # the error plots' RMS window


def true_parameters(r: CaseResult) -> dict[str, float]:
    """The plant's a1, a2, beta in the laws' scaled model (controllers.electrostatic.laws).

    a1 = k/(m w0^2), a2 = xi/(2 m w0 g0^3), beta = (eps A/(2 m w0^2 g0^3)) / B0 on the
    nominal scale; exact while the unit's gap is the nominal one (no spread).
    """
    dev = r.run.firmware.device
    c = Coefficients.of(dev.params, dev.scale)
    a1, a2, beta = c.ck, c.cd, c.ce / B0
    return {"a1": a1, "a2": a2, "beta": beta, "a1/beta": a1 / beta, "a2/beta": a2 / beta, "1/beta": 1 / beta}


def estimates(r: CaseResult) -> dict[str, np.ndarray]:
    """The law's parameter estimates over time, by what they estimate."""
    keys = ESTIMATES[r.case.law.split("-")[1]]
    return {name: r.run.monitor[key] for key, name in keys.items()}


def parameter_error(r: CaseResult) -> np.ndarray:
    """|theta^ - theta| / |theta| over time, theta the law's own parametrisation."""
    true, est = true_parameters(r), estimates(r)
    num = np.sqrt(sum((e - true[n]) ** 2 for n, e in est.items()))
    return num / np.sqrt(sum(true[n] ** 2 for n in est))


def velocity_error(r: CaseResult) -> np.ndarray:
    """Output feedback: the observer's x2^ minus the true x2, at each sample (both at sample k)."""
    return r.run.monitor["x2_hat"] - r.run.truth["v1"]


REGION_LOADS = (0.0, 0.1, 0.15, 0.2, 0.25, 0.3, 0.5)  # unmodelled load, of the spring force at full gap
REGION_TRANSITIONS = (0.5, 1.0, 3.0, 10.0)          # quintic move from 1 to 1.7, tau
REGION_LAWS = ("blf-of", "quad-of")


@lru_cache(maxsize=1)
def region() -> dict[str, np.ndarray]:
    """Min margin (g0; 0 = contact) per law over load x transition time: where the barrier claim holds."""
    from rig.sim.sweep import barrier_region
    return barrier_region(REGION_LAWS, REGION_LOADS, REGION_TRANSITIONS)


def checks_of(margins: dict[str, float], final: dict[str, float], inside: dict[str, bool],
              grid: dict[str, np.ndarray]) -> dict[str, bool]:
    """The paper's claims on per-run margins, final errors, in-barrier flags and the region grid."""
    blf, quad = grid["blf-of"], grid["quad-of"]
    contrast = (blf > 0) & (quad <= 0)
    return {"no contact with any barrier law, every paper task (the quadratic laws need not touch there)":
                all(v > 0 for k, v in margins.items() if k.startswith("blf")),
            "error decays (final mean |e| < 5e-3) without noise":
                all(final[f"{law} {sc}"] < 5e-3 for sc in SETPOINTS for law in ("blf-fs", "blf-of")),
            "with noise: inside the narrowed barrier":
                all(inside[f"{law} {sc}"] for sc in NOISE for law in ("blf-fs", "blf-of")),
            "region: the barrier law never touches where the quadratic law keeps its margin":
                not bool(np.any((blf <= 0) & (quad > 0))),
            "region: the barrier law keeps its margin where the quadratic law touches, in 3 cells or more":
                int(contrast.sum()) >= 3}


FINDINGS = {"no contact with any barrier law, every paper task (the quadratic laws need not touch there)": True,
            "error decays (final mean |e| < 5e-3) without noise": True,
            "with noise: inside the narrowed barrier": True,
            "region: the barrier law never touches where the quadratic law keeps its margin": True,
            "region: the barrier law keeps its margin where the quadratic law touches, in 3 cells or more": False}


def checks(r: dict[str, CaseResult]) -> dict[str, bool]:
    return checks_of({k: margin(v) for k, v in r.items()}, {k: final_error(v) for k, v in r.items()},
                     {k: in_barrier(v) for k, v in r.items()}, region())


def region_table(grid: dict[str, np.ndarray]) -> str:
    rows = []
    for i, load in enumerate(REGION_LOADS):
        rows.append([f"{load:g}", *[" / ".join("touch" if grid[law][i, j] <= 0 else f"{grid[law][i, j]:.3f}"
                                               for law in REGION_LAWS) for j in range(len(REGION_TRANSITIONS))]])
    return "\n".join([f"Barrier region: move 1 -> 1.7, min margin (g0) {' / '.join(REGION_LAWS)}, 20 tau",
                      format_table(["load \\ transition (tau)", *[f"{t:g}" for t in REGION_TRANSITIONS]], rows)])


def table(r: dict[str, CaseResult]) -> str:
    rows = [[label, margin(v), final_error(v), "yes" if in_barrier(v) else "NO",
             "CONTACT" if contact(v) else ""] for label, v in r.items()]
    return "\n".join(["Electrostatic actuator, 100 tau per task, estimates 30 % off, through the frames",
                      format_table(["law / task", "min margin (g0)", "final |e| (x1)", "in barrier",
                                    ""], rows),
                      "margin: smallest distance to an insulating layer (d = 0.1 g0) over the run",
                      "", region_table(region())])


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
    paths = [save(fig, out / "reproduce-electrostatic-tasks.png")]
    grid = region()
    fig, axes = figure(1, len(REGION_LAWS))
    for ax, law in zip(axes[0], REGION_LAWS):
        im = ax.imshow(grid[law], origin="lower", cmap="RdYlGn", vmin=0, vmax=0.2, aspect="auto")
        ax.set_xticks(range(len(REGION_TRANSITIONS)), [f"{t:g}" for t in REGION_TRANSITIONS])
        ax.set_yticks(range(len(REGION_LOADS)), [f"{x:g}" for x in REGION_LOADS])
        ax.set_xlabel("transition time to 1.7 (tau)")
        ax.set_ylabel("unmodelled load")
        ax.set_title(f"{law}: min margin (g0), red = contact", fontsize=9)
        fig.colorbar(im, ax=ax)
    paths.append(save(fig, out / "reproduce-electrostatic-region.png"))
    paths.append(adaptation_plot(r, out / "reproduce-electrostatic-adaptation.png"))
    return paths


def adaptation_plot(r: dict[str, CaseResult], path: Path) -> Path:
    """The adaptive laws' estimates against the plant's values, and the observer's velocity error."""
    fig, axes = figure(2, 2)
    for ax, law in zip(axes[0], ("blf-fs", "blf-of")):
        res = r[f"{law} sine"]
        plot_estimates(ax, res.run.t, estimates(res), true_parameters(res),
                       f"{law} sine: estimates (start 30 % off)")
    laws = {"blf-fs": "--", "blf-of": "-"}
    plot_errors(axes[1][0], {f"{law} {sc}": (r[f"{law} {sc}"].run.t, parameter_error(r[f"{law} {sc}"]))
                             for law in laws for sc in ADAPTATION_TASKS},
                "|theta^ - theta| / |theta|", "parameter estimation error (dashed: blf-fs)",
                window=WINDOW_TAU, styles={f"{law} {sc}": ls for law, ls in laws.items() for sc in ADAPTATION_TASKS})
    plot_errors(axes[1][1], {f"blf-of {sc}": (r[f"blf-of {sc}"].run.t, velocity_error(r[f"blf-of {sc}"]))
                             for sc in ADAPTATION_TASKS},
                f"x2^ - x2, RMS per {WINDOW_TAU:g} tau (g0 per tau)", "blf-of: the observer's velocity error",
                window=WINDOW_TAU)
    finish_axes(axes, "tau")
    return save(fig, path)
