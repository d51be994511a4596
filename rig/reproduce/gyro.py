"""MEMS gyroscope (Lu, Fei 2017): tracking and observer error, on the emulated ASIC.

The shape to reproduce: both axes track (RMS error over the second half below
2 % of the reference amplitude) with the sinusoidal and with the random
disturbance, using measured positions only; the observer's position error
stays bounded.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rig.reproduce import Case, CaseResult, after, figure, format_table, save

AMPLITUDE = {"x": 1.0, "y": 1.2}  # xd = sin(4.17 tau), yd = 1.2 sin(5.11 tau) [lit]
CASES = [Case(f"{law} {sc}", law, sc) for law in ("rbf-bs", "pd") for sc in ("sine", "random")] + [
    Case("rbf-bs nominal", "rbf-bs", "nominal")]
SKIP = 15.0


def observer_error(r: CaseResult) -> float:
    """max |q - q^| over the second half.

    The observer's ``xhat`` after step k is its prediction for the next sample
    (it propagates over the held drive), so it is compared with the true
    position at sample k + 1.
    """
    res = r.run
    if "xhat" not in res.monitor:
        return float("nan")
    sel = after(res, SKIP)[:-1]
    ex = np.abs(res.truth["x"][1:] - res.monitor["xhat"][:-1])[sel]
    ey = np.abs(res.truth["y"][1:] - res.monitor["yhat"][:-1])[sel]
    return float(max(ex.max(), ey.max()))


def rms_percent(r: CaseResult, axis: str) -> float:
    return 100.0 * r.indices[f"RMS_{axis}"] / AMPLITUDE[axis]


def checks_of(rms: dict[str, dict[str, float]], obs: dict[str, float]) -> dict[str, bool]:
    """Claims on the RMS errors (% of amplitude, per label and axis) and observer errors per label."""
    dist = ("sine", "random")
    return {"rbf-bs: RMS error < 1 % of amplitude on both axes, both disturbances":
                all(rms[f"rbf-bs {sc}"][a] < 1.0 for sc in dist for a in "xy"),
            "rbf-bs: RMS error at most a quarter of PD's, both axes, both disturbances":
                all(rms[f"rbf-bs {sc}"][a] <= 0.25 * rms[f"pd {sc}"][a] for sc in dist for a in "xy"),
            "observer position error bounded (< 1e-3)": all(obs[f"rbf-bs {sc}"] < 1e-3 for sc in dist),
            "random disturbance: larger error than the sinusoidal one (the paper), by 10 % or more":
                all(rms["rbf-bs random"][a] > 1.1 * rms["rbf-bs sine"][a] for a in "xy")}


FINDINGS = {"rbf-bs: RMS error < 1 % of amplitude on both axes, both disturbances": True,
            "rbf-bs: RMS error at most a quarter of PD's, both axes, both disturbances": True,
            "observer position error bounded (< 1e-3)": True,
            "random disturbance: larger error than the sinusoidal one (the paper), by 10 % or more": False}


def checks(r: dict[str, CaseResult]) -> dict[str, bool]:
    return checks_of({k: {a: rms_percent(v, a) for a in "xy"} for k, v in r.items()},
                     {k: observer_error(v) for k, v in r.items()})


def table(r: dict[str, CaseResult]) -> str:
    rows = [[label, res.indices["RMS_x"], res.indices["RMS_y"], rms_percent(res, "x"),
             rms_percent(res, "y"), observer_error(res)] for label, res in r.items()]
    return "\n".join(["Gyroscope, second half of each 30-unit run (tau = w0 t), through the frames",
                      format_table(["law / disturbance", "RMS ex", "RMS ey", "ex % amp", "ey % amp",
                                    "max |q - q^|"], rows)])


def plots(r: dict[str, CaseResult], out: Path) -> list[Path]:
    fig, axes = figure(3, 2)
    for col, sc in enumerate(("sine", "random")):
        res = r[f"rbf-bs {sc}"].run
        for row, axis in enumerate("xy"):
            ax = axes[row][col]
            ax.plot(res.t, res.monitor[f"ref_{axis}"], "k:", lw=1, label="reference")
            ax.plot(res.t, res.monitor[f"ref_{axis}"] + res.monitor[f"err_{axis}"], lw=0.8, label="measured")
            ax.set_ylabel(f"{axis} ({sc} disturbance)")
            ax.legend(fontsize=7)
        ax = axes[2][col]
        ax.plot(res.t, res.monitor["err_x"], lw=0.6, label="e_x")
        ax.plot(res.t, res.monitor["err_y"], lw=0.6, label="e_y")
        ax.set_ylim(-0.05, 0.05)
        ax.set_ylabel("tracking error")
        ax.set_xlabel("tau")
        ax.legend(fontsize=7)
    return [save(fig, out / "reproduce-gyro-tracking.png")]
