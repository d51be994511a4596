"""Closed loop of the hydraulic Device and Controller, tick by tick, no bus (pure helper).

Each tick: the sensor values are quantised to the DBC's LSB (Position 16-bit over
0..0.1 m, P1/P2 12-bit over 0..4e6 Pa), the controller computes the command, the command
is quantised to SpoolCmd's int16 LSB (1/32767), the device holds it over the next tick.
That is the order of the rig: sensor frame k, command k, device tick k+1.
Indices are over t >= the scenario's skip, on the true piston position.

``python tests/closed_loop_hydraulic.py`` prints Table 4 and the Fig. 4 comparison.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Mapping

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controllers.hydraulic import SCENARIOS, Controller, indices  # noqa: E402
from firmware_sim.hydraulic.board import Device, DeviceOptions  # noqa: E402

POS_LSB = 0.1 / 65535
P_LSB = 4e6 / 4095
CMD_LSB = 1.0 / 32767


def quantise(value: float, lsb: float) -> float:
    """Round to the nearest multiple of ``lsb`` (what the codec sends)."""
    return round(value / lsb) * lsb


def run(law: str, scenario: str, *, seed: int = 0, device_options: Mapping[str, Any] | None = None,
        law_options: Mapping[str, Any] | None = None, duration: float | None = None) -> dict[str, Any]:
    """Run ``law`` on ``scenario``; return the indices and the series (t, r, x, u)."""
    sc = SCENARIOS[scenario]
    options = DeviceOptions.from_mapping({**sc.device_options, **(device_options or {})})
    dev = Device(seed=seed, options=options)
    ctrl = Controller(law, scenario, **(law_options or {}))
    n = round((sc.duration if duration is None else duration) / dev.dt)
    t, r, x, u, faults = [], [], [], [], set()
    for k in range(n):
        s = dev.sense()
        q = {"Position": quantise(s["Position"], POS_LSB),
             "P1": quantise(s["P1"], P_LSB), "P2": quantise(s["P2"], P_LSB)}
        cmd = ctrl.step(q, k)
        t.append(k * dev.dt)
        r.append(ctrl.monitor()["r"])
        x.append(dev.plant.x[0])
        u.append(quantise(cmd["SpoolCmd"], CMD_LSB))
        dev.apply({"SpoolCmd": u[-1]})
        dev.step()
        faults |= dev.limit_faults()
    i0 = round(sc.skip / dev.dt)
    result = indices([xi - ri for xi, ri in zip(x[i0:], r[i0:])], u[i0:])
    result.update(t=t, r=r, x=x, u=u, faults=faults)
    return result


def table(seed: int = 0) -> list[tuple[str, dict[str, float], dict[str, float]]]:
    """Table 4: (test, BC-TD indices, PI indices)."""
    return [(name, run("bc-td", name, seed=seed), run("pi", name, seed=seed))
            for name in ("test1", "test2", "test3")]


def main() -> None:
    print("Table 4 (emulated rig, beta 1.5e8; IAPE m, IMSE m^2, IMSC V^2)")
    print(f"{'test':6} {'IAPE BC-TD':>11} {'IAPE PI':>9} {'IMSE BC-TD':>11} {'IMSE PI':>9} "
          f"{'IMSC BC-TD':>11} {'IMSC PI':>9}")
    for name, a, b in table():
        print(f"{name:6} {a['IAPE']:11.3e} {b['IAPE']:9.3e} {a['IMSE']:11.3e} {b['IMSE']:9.3e} "
              f"{a['IMSC']:11.3g} {b['IMSC']:9.3g}")
    print("Fig. 4 (sim: 40 + 20 sin(4 pi t) mm, LVDT noise)")
    bctd, bc = run("bc-td", "sim"), run("bc", "sim")
    for name, res in (("BC-TD", bctd), ("BC", bc)):
        print(f"{name:6} IAPE {res['IAPE']:.3e}  IMSE {res['IMSE']:.3e}  IMSC {res['IMSC']:.3g}")
    print(f"BC / BC-TD: IAPE x{bc['IAPE'] / bctd['IAPE']:.1f}, IMSE x{bc['IMSE'] / bctd['IMSE']:.1f}, "
          f"IMSC x{bc['IMSC'] / bctd['IMSC']:.1f}")


if __name__ == "__main__":
    main()
