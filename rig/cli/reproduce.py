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
    p.add_argument("--plots", action="store_true", help="write the plots (the default; with --out "
                   "docs/images the README's reproduce-*.png)")
    p.add_argument("--gains", type=Path, action="append", default=[], metavar="FILE",
                   help="a gains file of `rig tune` (repeatable): its law's tuned gains replace the "
                        "committed ones in rig/sim/reproduce/gains/")
    p.add_argument("--strict", action="store_true",
                   help="exit 1 when a paper claim does not hold (default: exit 1 only when a claim's "
                        "outcome differs from what this model is documented to show)")
    return p


def run(args: argparse.Namespace) -> int:
    from rig.sim.reproduce import module, run_cases
    from rig.sim.tune import load_gains

    for path in args.gains:
        load_gains(path)  # a bad file fails before any run

    args.out.mkdir(parents=True, exist_ok=True)
    failed = 0
    for device in args.devices or common.DEVICES:
        mod = module(device)
        t0 = time.monotonic()
        cases = mod.cases(args.gains) if hasattr(mod, "cases") else mod.CASES
        results = run_cases(device, cases, progress=lambda s: print(f"  running {s}", file=sys.stderr))
        print(mod.table(results))
        findings = getattr(mod, "FINDINGS", {})
        for claim, ok in mod.checks(results).items():
            expected = findings.get(claim, True)
            note = "" if ok == expected else "  (differs from the documented finding)"
            print(f"  [{'holds' if ok else 'does not hold'}] {claim}{note}")
            failed += (not ok) if args.strict else (ok != expected)
        if not args.no_plots:
            for path in mod.plots(results, args.out):
                print(f"  plot: {path}")
        print(f"  ({len(cases)} runs in {time.monotonic() - t0:.1f} s)\n")
    return 1 if failed else 0
