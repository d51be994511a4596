"""``rig campaign run FILE``: a campaign file in lockstep (local pool or Dask); ``rig campaign [DEVICE]``: the fault table."""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from rig.cli import common


def _workers(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"--workers must be >= 1, got {n}")
    return n


def _runs(text: str) -> list[int]:
    """``3``, ``0-9``, ``1,5,7``: run numbers."""
    out: list[int] = []
    for part in filter(None, text.split(",")):
        lo, dash, hi = part.partition("-")
        out.extend(range(int(lo), int(hi) + 1) if dash else [int(lo)])
    return out


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("campaign", help="test campaigns: `run FILE` (TOML, lockstep), or the fault table",
                       description="`rig campaign run FILE`: run a campaign file (examples/campaigns/) in "
                                   "lockstep on local processes or a Dask cluster; results as Parquet, a "
                                   "summary with the pass rate, plots, failing runs' recordings; resumes "
                                   "an interrupted campaign. `rig campaign [DEVICE]`: each fault kind "
                                   "against a device in lockstep, as a table (docs/faults.md).")
    p.add_argument("device", nargs="?", default="hydraulic", choices=(*common.DEVICES, "run"),
                   help="`run` (then FILE), or which board for the fault table (default hydraulic)")
    p.add_argument("file", nargs="?", type=Path, default=None, help="with `run`: the campaign file")
    g = p.add_argument_group("rig campaign run FILE")
    g.add_argument("--workers", type=_workers, default=None,
                   help="local worker processes (default: all cores)")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="a Dask distributed scheduler, e.g. tcp://127.0.0.1:8786 (pip install 'hilrig[dask]')")
    g.add_argument("--out", type=Path, default=None,
                   help="results folder (default campaigns/<name>/ under logs/); rerun to resume")
    g.add_argument("--only", type=_runs, default=None, metavar="RUNS",
                   help="only these runs, e.g. 17 or 0-9,12 (to re-run a case)")
    g.add_argument("--keep-recordings", action="store_true",
                   help="keep every run's MCAP (failing runs always keep theirs)")
    g.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    f = p.add_argument_group("rig campaign [DEVICE]")
    f.add_argument("--seed", type=int, default=0, help="seed of the faults and the device")
    f.add_argument("--seconds", type=common.positive_float, default=1.5,
                   help="simulated seconds per lockstep case (default 1.5)")
    f.add_argument("--realtime-seconds", type=common.positive_float, default=None,
                   help="also a real-time rig run of this many seconds with faults")
    f.add_argument("--study-runs", type=int, default=0,
                   help="also the electrostatic study: this many seeded runs (the issue's: 200)")
    return p


def run(args: argparse.Namespace) -> int:
    if args.device == "run":
        return run_file(args)
    if args.file is not None:
        raise common.ConfigError(f"unexpected argument {args.file}: did you mean `rig campaign run {args.file}`?")
    from rig.sim.faultcampaign import electrostatic_study, format_rows, realtime_row, run_campaign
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


def run_file(args: argparse.Namespace) -> int:
    """Exit 0 when every run passed, 1 when some failed (the summary says which)."""
    from rig.sim.campaigns import report, runner
    from rig.sim.campaigns.spec import load_campaign
    if args.file is None:
        raise common.ConfigError("rig campaign run needs a campaign FILE (see examples/campaigns/)")
    if args.workers is not None and args.scheduler is not None:
        raise common.ConfigError("give --workers (local) or --scheduler (Dask), not both")
    campaign = load_campaign(args.file)
    out = args.out if args.out is not None else Path("logs") / "campaigns" / campaign.name
    if args.only is not None:
        bad = [i for i in args.only if not 0 <= i < campaign.total]
        if bad:
            raise common.ConfigError(f"--only {bad[0]}: this campaign has runs 0..{campaign.total - 1}")
    res = runner.run(campaign, out, workers=args.workers, scheduler=args.scheduler, only=args.only,
                     keep_recordings=args.keep_recordings)
    table = report.write_table(res.rows, out / "results.parquet")
    text = report.summary(campaign, res.rows, out)
    (out / "summary.txt").write_text(text + "\n")
    print(text)
    where = [f"table {table}"]
    if not args.no_plots and res.rows:
        where += [f"plot {p}" for p in report.plots(campaign, res.rows, out / "plots")]
    print(f"{res.ran} run(s) now in {res.wall_s:.1f} s; " + "; ".join(where))
    return 0 if all(r["passed"] for r in res.rows) else 1
