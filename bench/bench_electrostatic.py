"""Benchmark of the electrostatic device and laws: CPU microseconds per 1 ms tick.

``python bench/bench_electrostatic.py [--short]`` prints, median of several runs:
- Device.step() + sense() per tick, beside solve_ivp (Radau, rtol 1e-10) integrating the
  same plant over the same tick in the same run (ratio); goal <= 150 us;
- Controller.step per law, beside the 1 ms period; goal <= 100 us.
The device runs a closed-loop sine tracking task (the plate moves over 0.4..1.6 g0).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scipy.integrate import solve_ivp  # noqa: E402

from controllers.electrostatic import LAWS, Controller  # noqa: E402
from firmware_sim.electrostatic.board import Device, DeviceOptions  # noqa: E402
from firmware_sim.electrostatic.params import NOMINAL  # noqa: E402
from firmware_sim.electrostatic.plant import dynamics  # noqa: E402


def record(law: str, ticks: int) -> tuple[list[dict[str, float]], list[dict[str, float]], list[list[float]]]:
    """A closed-loop run: its sensor frames, commands and states (for replaying the parts)."""
    dev = Device(options=DeviceOptions(sense_velocity=not law.endswith("-of")))
    ctl = Controller(law, "sine")
    sensors, commands, states = [], [], []
    for k in range(ticks):
        s = dev.sense()
        c = ctl.step(s, k)
        t = dev.truth()
        sensors.append(s), commands.append(c), states.append([t["x1"], t["v1"]])
        dev.apply(c)
        dev.step()
    return sensors, commands, states


def time_device(commands: list[dict[str, float]]) -> float:
    dev = Device()
    t0 = time.process_time()
    for c in commands:
        dev.apply(c)
        dev.step()
        dev.sense()
    return (time.process_time() - t0) / len(commands) * 1e6


def time_near_contact(ticks: int) -> float:
    """Worst case: the plate at rest 0.002 g0 outside the top layer (stiffest squeeze film, ~20 sub-steps)."""
    dev = Device()
    stepper = dev._stepper
    t0 = time.process_time()
    for _ in range(ticks):
        x1, _, contact = stepper.step(0.102, 0.0, 0.0, 0.0)
        dev.sense()
    assert not contact and x1 > 0.102
    return (time.process_time() - t0) / ticks * 1e6


def time_ivp(commands: list[dict[str, float]], states: list[list[float]]) -> float:
    dt = NOMINAL.dtau
    t0 = time.process_time()
    for k, (c, x) in enumerate(zip(commands, states)):
        solve_ivp(dynamics, (k * dt, (k + 1) * dt), x, method="Radau", rtol=1e-10, atol=1e-12,
                  args=((c["Va"], c["Vb"]), NOMINAL))
    return (time.process_time() - t0) / len(commands) * 1e6


def time_law(law: str, sensors: list[dict[str, float]]) -> float:
    ctl = Controller(law, "sine")
    t0 = time.process_time()
    for k, s in enumerate(sensors):
        ctl.step(s, k)
    return (time.process_time() - t0) / len(sensors) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--short", action="store_true", help="fewer ticks and runs (CI)")
    args = ap.parse_args()
    ticks, runs, ivp_ticks = (1000, 3, 100) if args.short else (5000, 5, 500)
    sensors, commands, states = record("blf-fs", ticks)
    dev_us = statistics.median(time_device(commands) for _ in range(runs))
    ivp_us = statistics.median(time_ivp(commands[:ivp_ticks], states[:ivp_ticks]) for _ in range(runs))
    print(f"{'part':28s} {'us/tick':>9s} {'baseline':>22s} {'ratio':>7s} {'goal':>6s}")
    print(f"{'device step+sense':28s} {dev_us:9.1f} {'solve_ivp Radau ' + format(ivp_us, '.0f') + ' us':>22s} "
          f"{ivp_us / dev_us:7.0f}x {'<=150':>6s} {'ok' if dev_us <= 150 else 'MISS'}")
    worst = statistics.median(time_near_contact(ticks // 10) for _ in range(runs))
    n = Device()._stepper.substeps(0.102, 0.0, 0.0)
    print(f"{'device near contact (worst)':28s} {worst:9.1f} {str(n) + ' RK4 sub-steps':>22s} {'':>7s} {'<=150':>6s} "
          f"{'ok' if worst <= 150 else 'MISS'}")
    for law in LAWS:
        s_law = record(law, ticks)[0] if law.endswith("-of") else sensors
        us = statistics.median(time_law(law, s_law) for _ in range(runs))
        print(f"{'Controller.step ' + law:28s} {us:9.1f} {'period 1000 us':>22s} {us / 1000:7.3f} "
              f"{'<=100':>6s} {'ok' if us <= 100 else 'MISS'}")
    print(f"({ticks} ticks x {runs} runs, median; solve_ivp over {ivp_ticks} ticks; CPU time)")


if __name__ == "__main__":
    main()
