"""Closed loop without a bus: the electrostatic Device and a Controller stepped tick by tick.

Sensor and command values are quantised to the DBC's LSBs (firmware_sim/electrostatic/electrostatic.dbc),
as the codec would.  ``python tests/closed_loop_electrostatic.py`` prints the paper-style table.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script from anywhere
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controllers.electrostatic import SCENARIOS, Controller
from firmware_sim.electrostatic.board import Device, DeviceOptions

# DBC LSBs (checked against the DBC by tests/test_law_electrostatic.py)
LSB = {"Gap": 1e-10, "Velocity": 2e-5, "Va": 0.0003125, "Vb": 0.0003125}


def quantise(values: dict[str, float]) -> dict[str, float]:
    """Round each signal to its DBC resolution."""
    return {k: round(v / LSB[k]) * LSB[k] for k, v in values.items()}


@dataclass(frozen=True)
class Result:
    """One run's figures, in units of g0 (x1) unless named otherwise."""

    law: str
    scenario: str
    min_margin: float     # smallest distance to an insulating layer over the run (x1 units)
    contact: bool         # the plate hit an electrode (device fault 2)
    final_error: float    # mean |x1 - yd| over the last 10 tau
    max_error: float      # max |x1 - yd| after the scenario's skip
    barrier_ok: bool      # the law's (filtered) z1 stayed inside its (narrowed) barrier
    max_voltage: float


def run(law: str, scenario: str, duration: float | None = None, seed: int = 1,
        device: dict[str, Any] | None = None, **law_options: Any) -> Result:
    """Run ``law`` on ``scenario`` for ``duration`` tau (default: the scenario's)."""
    sc = SCENARIOS[scenario]
    options = {**sc.device_options, **(device or {})}
    if law.endswith("-of"):
        options["sense_velocity"] = False
    dev = Device(seed=seed, options=DeviceOptions.from_mapping(options))
    ctl = Controller(law, scenario, **law_options)
    ka = ctl.gains.ka - ctl.gains.margin
    kb = ctl.gains.kb - ctl.gains.margin
    lo = dev.params.d / dev.scale.g0  # the insulating layers, in x1
    hi = (2.0 * dev.params.g0 - dev.params.d) / dev.scale.g0
    n = round((duration or sc.duration) / dev.dt)
    tail = round(10.0 / dev.dt)
    margin, max_err, vmax, tail_err, barrier_ok = math.inf, 0.0, 0.0, 0.0, True
    for k in range(n):
        cmd = quantise(ctl.step(quantise(dev.sense()), k))
        dev.apply(cmd)
        mon = ctl.monitor()
        barrier_ok &= -ka < mon["z1"] < kb
        dev.step()
        x1 = dev.truth()["x1"]
        margin = min(margin, x1 - lo, hi - x1)
        err = abs(x1 - sc.reference((k + 1) * dev.dt)[0])
        if (k + 1) * dev.dt >= sc.skip:
            max_err = max(max_err, err)
        if k >= n - tail:
            tail_err += err / tail
        vmax = max(vmax, cmd["Va"], cmd["Vb"])
        if dev.limit_faults():
            break
    contact = 2 in dev.limit_faults()
    return Result(law, scenario, 0.0 if contact else margin, contact,
                  math.inf if contact else tail_err, math.inf if contact else max_err,
                  barrier_ok and not contact, vmax)


TABLE = [(law, sc) for sc in ("sp0.3", "sp0.6", "sp1.4", "sp1.7", "sine")
         for law in ("blf-fs", "blf-of")] + \
        [(law, sc) for sc in ("noise0.005", "noise0.01") for law in ("blf-fs", "blf-of")] + \
        [(law, sc) for sc in ("sp1.7-fast", "sp1.7-load") for law in ("blf-fs", "quad-fs", "blf-of", "quad-of")]


def main(duration: float | None = None) -> None:
    print(f"{'law':8s} {'scenario':11s} {'min margin':>10s} {'final |e|':>10s} {'max |e|':>9s} "
          f"{'in barrier':>10s} {'max V':>6s}")
    for law, sc in TABLE:
        r = run(law, sc, duration)
        print(f"{law:8s} {sc:11s} {r.min_margin:10.4f} {r.final_error:10.2e} {r.max_error:9.2e} "
              f"{str(r.barrier_ok):>10s} {r.max_voltage:6.2f}" + ("  CONTACT" if r.contact else ""))
    print("margins in units of g0 = 2 um (distance to the insulating layer); errors in x1 = x/g0")


if __name__ == "__main__":
    main(float(sys.argv[1]) if len(sys.argv) > 1 else None)
