"""Benchmark of ``rig tune``: closed-loop evaluations per second in lockstep, beside one run's speed.

    python bench/bench_tune.py [--budget 20]

One lockstep run of the training task (4 s of the servo valve board, PI) is timed alone
(ticks per CPU second); then a tuning of PI with ``--budget`` evaluations, each the same
lockstep run: evaluations per CPU second and per wall second, and the optimiser's
overhead (tuning CPU minus the runs' CPU).  CPU time (``time.process_time``) does not
depend on the other processes of a shared machine; wall time does (the load is printed).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import load_text, table  # noqa: E402
from rig.sim.tune import closed_loop, tune  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", type=int, default=20)
    args = ap.parse_args()
    gains = {"kp": 230.0, "ki": 4.4e4}
    runs = []
    for _ in range(3):
        c0 = time.process_time()
        res = closed_loop("hydraulic", "pi", gains, "train")
        runs.append(time.process_time() - c0)
    one = min(runs)
    ticks = len(res.t)
    c0, w0 = time.process_time(), time.monotonic()
    out = tune("hydraulic", "pi", budget=args.budget, seed=0)
    cpu, wall = time.process_time() - c0, time.monotonic() - w0
    print(table(["measure", "value"], [
        ["one lockstep run (train, 4 s model time)", f"{one:.3f} s CPU, {ticks / one:,.0f} ticks/s"],
        [f"rig tune pi, {out.evaluations} evaluations", f"{cpu:.1f} s CPU, {wall:.1f} s wall"],
        ["evaluations per CPU second", f"{out.evaluations / cpu:.2f} (one run alone: {1 / one:.2f})"],
        ["evaluations per wall second", f"{out.evaluations / wall:.2f}"],
        ["optimiser overhead per evaluation", f"{(cpu - out.evaluations * one) / out.evaluations * 1e3:.1f} ms"],
    ], first_width=44))
    print(load_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
