"""``rig tune DEVICE --controller NAME``: tune a law's gains in lockstep and write a gains file."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rig.cli import common


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("tune", help="tune a control law's gains (lockstep, differential evolution)",
                       description="Tune the law's gains on the device's training task with "
                                   "scipy's differential evolution: every evaluation is a lockstep "
                                   "run through the real frames; the cost, bounds, population and "
                                   "seed are the same for every law (rig/sim/tune.py). Writes a TOML "
                                   "gains file that `rig run/control/reproduce --gains` read.")
    common.add_device_argument(p)
    p.add_argument("--controller", required=True, help="the law to tune, e.g. pi or bc-td")
    p.add_argument("--budget", type=int, default=80,
                   help="closed-loop evaluations (default 80; rounded down to whole generations)")
    p.add_argument("--seed", type=int, default=0, help="seed of the optimiser and the runs (default 0)")
    p.add_argument("--out", type=Path, required=True, help="gains file to write (TOML)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def run(args: argparse.Namespace) -> int:
    from rig.sim.tune import COST_TEXT, gains_text, space, training_scenario, tune, write_gains

    bounds = space(args.device, args.controller)
    scenario = training_scenario(args.device)
    print(f"tuning {args.device} {args.controller} on {scenario}: {', '.join(bounds)}; "
          f"budget {args.budget}, seed {args.seed}; cost: {COST_TEXT[args.device]}", file=sys.stderr)

    def progress(n: int, best: float) -> None:
        if not args.quiet and (n % 10 == 0 or n == args.budget):
            print(f"  {n:4d} evaluations, best cost {best:.4g}", file=sys.stderr)

    res = tune(args.device, args.controller, budget=args.budget, seed=args.seed, progress=progress)
    write_gains(args.out, res)
    print(f"{args.device} {args.controller}: {gains_text(res.gains)}; cost {res.cost:.4g} after "
          f"{res.evaluations} "
          f"evaluations ({res.population} x {res.generations}) in {res.seconds:.1f} s "
          f"({res.evaluations / res.seconds:.2f} evaluations/s)")
    print(f"gains: {args.out}")
    return 0
