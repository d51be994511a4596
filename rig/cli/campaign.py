"""``rig campaign [DEVICE]``: every fault kind in lockstep (and a short real-time run), as a table."""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from rig.cli import common


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("campaign", help="fault campaign: inject each fault kind, show detection",
                       description="Run each fault kind against a device in lockstep: injected and "
                                   "detected counts, who detected it, latency, reaction, frames on the "
                                   "bus vs recorded. Optionally a real-time run and the electrostatic "
                                   "contact study. See docs/faults.md.")
    p.add_argument("device", nargs="?", default="hydraulic", choices=common.DEVICES,
                   help="which board (default hydraulic)")
    p.add_argument("--seed", type=int, default=0, help="seed of the faults and the device")
    p.add_argument("--seconds", type=common.positive_float, default=1.5,
                   help="simulated seconds per lockstep case (default 1.5)")
    p.add_argument("--realtime-seconds", type=common.positive_float, default=None,
                   help="also a real-time rig run of this many seconds with faults")
    p.add_argument("--study-runs", type=int, default=0,
                   help="also the electrostatic study: this many seeded runs (the issue's: 200)")
    return p


def run(args: argparse.Namespace) -> int:
    from rig.campaign import electrostatic_study, format_rows, realtime_row, run_campaign
    if args.study_runs < 0:
        raise common.ConfigError(f"--study-runs must be >= 0, got {args.study_runs}")
    rows = run_campaign(args.device, seed=args.seed, seconds=args.seconds)
    if args.realtime_seconds is not None:
        with tempfile.TemporaryDirectory(prefix="hilrig-campaign-") as tmp:
            rows.append(realtime_row(args.device, args.realtime_seconds, Path(tmp) / "run.mcap",
                                     seed=args.seed))
    print(f"fault campaign: {args.device}, seed {args.seed}, {args.seconds:g} s per lockstep case")
    print(format_rows(rows))
    ok = all(r.frames_bus == r.frames_recorded for r in rows)
    if args.study_runs:
        s = electrostatic_study(args.study_runs, seed0=args.seed)
        print(f"electrostatic study: {s.runs} runs, spread 30 %, noise 0.01, 1 % frame loss "
              f"({s.frames_lost} of {s.frames_sent} frames dropped): {s.contacts} contacts, "
              f"minimum margin {s.min_margin:.4f} g0 (seed {s.worst_seed})")
        ok = ok and s.contacts == 0
    return 0 if ok else 1
