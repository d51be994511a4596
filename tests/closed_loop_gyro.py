"""Closed loop of the gyroscope without a bus: Device and Controller stepped tick by tick.

Sensor values are quantised to the DBC's LSB (PosX/PosY 1e-4) and commands to
theirs (ForceX/ForceY 0.1), as the frame codec would.  ``python tests/closed_loop_gyro.py``
prints the paper-style table (run from the repository root).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

if __package__ in (None, ""):   # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controllers.gyro import SCENARIOS, Controller  # noqa: E402
from firmware_sim.gyro.board import Device, DeviceOptions  # noqa: E402
from firmware_sim.gyro.params import NOMINAL  # noqa: E402

POS_LSB, FORCE_LSB = NOMINAL.pos_lsb, NOMINAL.force_lsb


def quantise(value: float, lsb: float) -> float:
    """Round to the nearest multiple of ``lsb`` (the codec's raw integer)."""
    return round(value / lsb) * lsb


@dataclass(frozen=True)
class Result:
    """Indices of one run over t >= skip; errors in normalised position."""

    law: str
    scenario: str
    rms_x: float       # RMS of x - xd
    rms_y: float
    rel_x: float       # rms_x / reference amplitude
    rel_y: float
    max_err: float     # largest |q - qd| on either axis
    obs_max: float     # largest |q - q^| (observer position-estimation error), NaN for pd
    u_max: float       # largest |u| on either axis
    faults: int        # ticks with a limit fault


def run(law: str = "rbf-bs", scenario: str = "sine", *, seed: int = 0,
        duration: float | None = None, device_options: Mapping[str, Any] | None = None,
        law_options: Mapping[str, Any] | None = None, quantised: bool = True,
        drop_every: int = 0) -> Result:
    """One closed-loop run; ``device_options`` are merged over the scenario's.

    ``drop_every = n > 0`` loses every n-th sensor frame: the controller skips that
    tick (and coasts over it at the next) and the device holds its last command.
    """
    sc = SCENARIOS[scenario]
    opts = DeviceOptions.from_mapping({**sc.device_options, **(device_options or {})})
    dev, ctl = Device(seed=seed, options=opts), Controller(law, scenario, **(law_options or {}))
    n = int(round((duration if duration is not None else sc.duration) / dev.dt))
    skip = int(round(min(sc.skip, 0.5 * n * dev.dt) / dev.dt))
    sx = sy = 0.0
    max_err = obs_max = u_max = 0.0
    faults = 0
    observed = law != "pd"
    for k in range(n):
        s = dev.sense()
        if drop_every and k % drop_every == drop_every - 1:
            dev.step()
            continue
        if quantised:
            s = {key: quantise(v, POS_LSB) for key, v in s.items()}
        cmd = ctl.step(s, k)
        if k >= skip:
            tr, mon = dev.truth(), ctl.monitor()
            ex, ey = tr["x"] - mon["ref_x"], tr["y"] - mon["ref_y"]
            sx, sy = sx + ex * ex, sy + ey * ey
            max_err = max(max_err, abs(ex), abs(ey))
            u_max = max(u_max, abs(cmd["ForceX"]), abs(cmd["ForceY"]))
        if quantised:
            cmd = {key: quantise(v, FORCE_LSB) for key, v in cmd.items()}
        dev.apply(cmd)
        dev.step()
        if observed and k >= skip:
            tr, mon = dev.truth(), ctl.monitor()
            obs_max = max(obs_max, abs(tr["x"] - mon["xhat"]), abs(tr["y"] - mon["yhat"]))
        faults += bool(dev.limit_faults())
    m = max(n - skip, 1)
    ax, ay = sc.reference[0].amplitude, sc.reference[1].amplitude  # type: ignore[index,union-attr]
    rx, ry = math.sqrt(sx / m), math.sqrt(sy / m)
    return Result(law, scenario, rx, ry, rx / ax, ry / ay, max_err,
                  obs_max if observed else math.nan, u_max, faults)


def table(results: list[Result]) -> str:
    """The paper-style table: RMS tracking error (and % of amplitude), observer error."""
    head = (f"{'scenario':<9}{'law':<8}{'RMS ex':>10}{'RMS ey':>10}{'ex %':>8}{'ey %':>8}"
            f"{'max|e|':>10}{'max|q-q^|':>11}{'max|u|':>9}")
    rows = [head, "-" * len(head)]
    for r in results:
        rows.append(f"{r.scenario:<9}{r.law:<8}{r.rms_x:>10.2e}{r.rms_y:>10.2e}"
                    f"{100 * r.rel_x:>8.3f}{100 * r.rel_y:>8.3f}{r.max_err:>10.2e}"
                    f"{r.obs_max:>11.2e}{r.u_max:>9.1f}")
    return "\n".join(rows)


def main() -> None:
    from controllers.gyro import LAWS
    results = [run(law, sc) for sc in SCENARIOS for law in LAWS]
    print("gyro closed loop, second half of each run (model units; amplitudes x 1.0, y 1.2)")
    print(table(results))


if __name__ == "__main__":
    main()
