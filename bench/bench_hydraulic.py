"""Benchmark of the servo valve board: CPU per 1 ms tick, and per control step.

    python bench/bench_hydraulic.py [--short]

Device: ``Device.step() + sense()`` per tick, beside ``solve_ivp`` (Radau, rtol 1e-10)
integrating the same plant over the same tick with the same held command, in the same
run (ratio).  Laws: ``Controller.step`` per law, beside the 1 ms period.  CPU time
(``time.process_time_ns``), median over several runs.  The plant's stepper in C beside
the same stepper in Python, interleaved.  Goals: device <= 150 us per
tick, every law <= 100 us per step.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scipy.integrate import solve_ivp  # noqa: E402

from controllers.hydraulic import LAWS, Controller  # noqa: E402
from firmware_sim.hydraulic.board import Device  # noqa: E402
from firmware_sim.hydraulic.plant import HydraulicPlant, dynamics  # noqa: E402

PERIOD_US = 1000.0


def command(k: int) -> float:
    return 0.3 * math.sin(2 * math.pi * 2.0 * k * 1e-3)


def device_us(ticks: int) -> float:
    dev = Device()
    t0 = time.process_time_ns()
    for k in range(ticks):
        dev.apply({"SpoolCmd": command(k)})
        dev.step()
        dev.sense()
    return (time.process_time_ns() - t0) / 1e3 / ticks


def plant_us(ticks: int, compiled: bool) -> float:
    """The plant's stepper alone, in C or in Python (the same bits)."""
    plant = HydraulicPlant(Device().params, compiled=compiled)
    t0 = time.process_time_ns()
    for k in range(ticks):
        plant.step(command(k))
    return (time.process_time_ns() - t0) / 1e3 / ticks


def solve_ivp_us(ticks: int) -> float:
    dev = Device()
    y, p = list(dev.plant.x), dev.params
    t0 = time.process_time_ns()
    for k in range(ticks):
        sol = solve_ivp(dynamics, (k * 1e-3, (k + 1) * 1e-3), y, method="Radau", rtol=1e-10,
                        atol=[1e-12, 1e-10, 1e-3, 1e-3, 1e-12, 1e-9], args=(command(k), p))
        y = sol.y[:, -1]
    return (time.process_time_ns() - t0) / 1e3 / ticks


def law_us(law: str, steps: int) -> float:
    """Controller.step on the sensor values of a device tracking test2 (realistic branches)."""
    dev, ctrl = Device(), Controller(law, "test2")
    sensed = []
    for k in range(steps):
        s = dev.sense()
        sensed.append(s)
        dev.apply(ctrl.step(s, k))
        dev.step()
    ctrl.reset()
    t0 = time.process_time_ns()
    for k, s in enumerate(sensed):
        ctrl.step(s, k)
    return (time.process_time_ns() - t0) / 1e3 / steps


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--short", action="store_true", help="fewer ticks and runs (CI)")
    args = ap.parse_args(argv)
    runs, ticks, ivp_ticks = (3, 500, 20) if args.short else (7, 3000, 100)
    dev = statistics.median(device_us(ticks) for _ in range(runs))
    ivp = statistics.median(solve_ivp_us(ivp_ticks) for _ in range(runs))
    print(f"hydraulic device step+sense: {dev:8.1f} us/tick   solve_ivp (Radau 1e-10) same tick: "
          f"{ivp:9.1f} us/tick   ratio {ivp / dev:6.1f}x   goal <= 150 us: {'ok' if dev <= 150 else 'MISSED'}")
    if HydraulicPlant(Device().params).compiled:  # interleaved runs, medians
        c, py = zip(*((plant_us(ticks, True), plant_us(ticks, False)) for _ in range(runs)))
        print(f"hydraulic plant step in C: {statistics.median(c):6.1f} us/tick   in Python: "
              f"{statistics.median(py):6.1f} us/tick   ratio {statistics.median(py) / statistics.median(c):5.1f}x")
    else:
        print("hydraulic plant step in C: not built (the Python stepper runs)")
    worst = 0.0
    for law in LAWS:
        us = statistics.median(law_us(law, ticks) for _ in range(runs))
        worst = max(worst, us)
        print(f"hydraulic law {law:6}: {us:8.1f} us/step   period {PERIOD_US:.0f} us   "
              f"{us / PERIOD_US:6.1%} of it   goal <= 100 us: {'ok' if us <= 100 else 'MISSED'}")
    return 0 if dev <= 150 and worst <= 100 else 1


if __name__ == "__main__":
    sys.exit(main())
