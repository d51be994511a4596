"""Benchmark of the gyroscope device and laws: CPU microseconds per 1 ms tick.

    python bench/bench_gyro.py [--short]

Prints, each beside its baseline measured in the same run: Device.step()+sense()
vs solve_ivp (LSODA, rtol 1e-10) integrating the same plant over the same tick,
and Controller.step for each law vs the 1 ms period.  Medians of several runs of
process CPU time.  Goals: device <= 150 us per tick, every law <= 100 us per step.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

if __package__ in (None, ""):   # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scipy.integrate import solve_ivp  # noqa: E402

from controllers.gyro import LAWS, Controller  # noqa: E402
from firmware_sim.gyro.board import Device, DeviceOptions  # noqa: E402
from firmware_sim.gyro.plant import dynamics  # noqa: E402

PERIOD_US = 1000.0


def _median_us(fn, n: int, runs: int) -> float:
    """Median over ``runs`` of the CPU time per call of ``fn(i)``, i = 0..n-1, in us."""
    out = []
    for _ in range(runs):
        t0 = time.process_time()
        for i in range(n):
            fn(i)
        out.append((time.process_time() - t0) / n * 1e6)
    return statistics.median(out)


def bench_device(n: int, runs: int) -> tuple[float, float]:
    dev = Device(options=DeviceOptions(disturbance="random", noise=True))
    dev.apply({"ForceX": 300.0, "ForceY": -200.0})

    def tick(_: int) -> None:
        dev.step()
        dev.sense()

    state = [0.1, 0.0, 0.0, 1.0]
    u, p = (300.0, -200.0), dev.params

    def ivp(_: int) -> None:
        solve_ivp(dynamics, (0.0, dev.dt), state, method="LSODA", rtol=1e-10, atol=1e-13, args=(u, p))

    return _median_us(tick, n, runs), _median_us(ivp, max(n // 20, 50), runs)


def bench_law(law: str, n: int, runs: int) -> float:
    ctl = Controller(law)
    sensors = [{"PosX": 0.001 * (i % 7), "PosY": -0.001 * (i % 5)} for i in range(64)]
    return _median_us(lambda i: ctl.step(sensors[i & 63], i), n, runs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--short", action="store_true", help="fewer ticks (CI)")
    args = ap.parse_args(argv)
    n, runs = (2000, 3) if args.short else (20000, 5)
    dev_us, ivp_us = bench_device(n, runs)
    print(f"gyro benchmark: median of {runs} runs, CPU time (process_time)")
    print(f"{'what':<34}{'us':>9}{'baseline us':>13}{'ratio':>9}{'goal':>9}")
    print(f"{'Device.step()+sense()':<34}{dev_us:>9.1f}{ivp_us:>13.1f}{dev_us / ivp_us:>9.4f}"
          f"{'<=150':>9}   baseline: solve_ivp LSODA, one tick")
    ok = dev_us <= 150.0
    for law in LAWS:
        us = bench_law(law, n, runs)
        ok &= us <= 100.0
        print(f"{'Controller.step ' + law:<34}{us:>9.1f}{PERIOD_US:>13.1f}{us / PERIOD_US:>9.4f}"
              f"{'<=100':>9}   baseline: the 1 ms period")
    print("all goals met" if ok else "GOAL MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
