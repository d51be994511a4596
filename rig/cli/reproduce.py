"""``rig reproduce [DEVICE ...]``: the papers' tables and plots, in lockstep through the frames."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from rig.cli import common


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("reproduce", help="reproduce the papers' results (tables and PNG plots)",
                       description="Run each paper's tasks with the device firmware and the controller "
                                   "exchanging the real encoded frames on simulated time "
                                   "(deterministic), print the paper's table, check the shape of its "
                                   "results and write the plots.")
    p.add_argument("devices", nargs="*", choices=common.DEVICES, metavar="DEVICE",
                   help=f"any of {', '.join(common.DEVICES)} (default: all)")
    p.add_argument("--out", type=Path, default=Path("logs/reproduce"), help="folder for the PNG plots")
    p.add_argument("--no-plots", action="store_true", help="tables only")
    return p


def run(args: argparse.Namespace) -> int:
    from rig.reproduce import module, run_cases

    args.out.mkdir(parents=True, exist_ok=True)
    failed = 0
    for device in args.devices or common.DEVICES:
        mod = module(device)
        t0 = time.monotonic()
        results = run_cases(device, mod.CASES, progress=lambda s: print(f"  running {s}", file=sys.stderr))
        print(mod.table(results))
        for claim, ok in mod.checks(results).items():
            print(f"  [{'ok' if ok else 'FAILED'}] {claim}")
            failed += not ok
        if not args.no_plots:
            for path in mod.plots(results, args.out):
                print(f"  plot: {path}")
        print(f"  ({len(mod.CASES)} runs in {time.monotonic() - t0:.1f} s)\n")
    return 1 if failed else 0
