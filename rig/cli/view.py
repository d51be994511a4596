"""``rig view``: a recording in the Rerun viewer, or saved as ``.rrd``."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "view", help="view a recording in Rerun (or save it as .rrd)",
        description="Turn an MCAP recording into a Rerun recording with a prepared layout: "
                    "measured output (reference and tracking error with a monitor series), "
                    "control inputs, device state, bus load, loop timing, events; every decoded "
                    "signal as /signals/<device>/<Message>/<Signal>. A truncated recording is "
                    "shown up to the damage.")
    p.add_argument("mcap", type=Path, help="the .mcap recording")
    p.add_argument("--save", type=Path, default=None, metavar="RRD",
                   help="write this .rrd instead of opening the viewer")
    return p


def run(args: argparse.Namespace) -> int:
    from rig.view import build_rrd, open_viewer

    rrd = args.save or args.mcap.with_suffix(".rrd")
    rows = build_rrd(args.mcap, rrd, monitor=_monitor(args.mcap))
    print(f"{len(rows)} series, {sum(rows.values())} rows -> {rrd}")
    if args.save is None:
        open_viewer(rrd)
    return 0


def _monitor(mcap: Path):
    """The controller's monitor series, once rig.replay provides it."""
    try:
        from rig.replay import monitor_series
    except ImportError:
        return None
    return monitor_series(mcap)
