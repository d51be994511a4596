"""``rig view``: recordings in the Rerun viewer, saved as ``.rrd``, or as a screenshot."""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "view", help="view recordings in Rerun (or save them as .rrd / a screenshot)",
        description="Turn MCAP recordings into a Rerun recording with a prepared layout, a tab per "
                    "device: reference and measured output, tracking error (with the barrier bounds "
                    "where the law has them), each control input with its limits, enable / fail-safe "
                    "/ NMT lanes, bus load against the budget, tick lateness and round trip, deadline "
                    "miss / watchdog / E2E markers, events; the law's internals in their own tab; a "
                    "markdown summary. Timelines: time since the run's first frame, epoch, tick. "
                    "Two or more recordings go on the same plots, aligned on each run's start. "
                    "A truncated recording is shown up to the damage.")
    p.add_argument("mcap", type=Path, nargs="+", help="the .mcap recording(s); several are compared")
    p.add_argument("--save", type=Path, default=None, metavar="RRD",
                   help="write this .rrd instead of opening the viewer")
    p.add_argument("--screenshot", type=Path, default=None, metavar="PNG",
                   help="render the view with the real viewer, headless (software Vulkan), to this PNG "
                        "instead of opening it (needs mesa-vulkan-drivers)")
    p.add_argument("--tab", default=None, help="the tab shown first, e.g. 'hydraulic internals'")
    p.add_argument("--gains", type=Path, default=None, metavar="FILE",
                   help="rebuild the law's internals with this gains file of `rig tune` (default: the "
                        "gains each recording says its controller ran); another device's or law's is refused")
    return p


def run(args: argparse.Namespace) -> int:
    from rig.viewing.view import build_rrd, open_viewer

    mcaps = args.mcap
    base = mcaps[0] if len(mcaps) == 1 else mcaps[0].with_name(f"{mcaps[0].stem}-vs-{len(mcaps) - 1}.mcap")
    with tempfile.TemporaryDirectory() as tmp:
        # a screenshot alone leaves no .rrd behind
        rrd = args.save or (Path(tmp) / "view.rrd" if args.screenshot else base.with_suffix(".rrd"))
        monitors = [_monitor(m, args.gains) for m in mcaps]
        rows = build_rrd(mcaps[0] if len(mcaps) == 1 else mcaps, rrd,
                         monitor=monitors[0] if len(mcaps) == 1 else monitors, active=args.tab,
                         tooltips=args.screenshot is None)
        print(f"{len(rows)} series, {sum(rows.values())} rows -> {rrd}")
        if args.screenshot is not None:
            from rig.viewing.screenshot import render
            print(f"screenshot -> {render(rrd, args.screenshot)}")
        elif args.save is None:
            open_viewer(rrd)
    return 0


def _monitor(mcap: Path, gains: Path | None):
    """The controller's monitor series, recomputed offline from the recording with its gains
    (None: the law cannot be made here, e.g. a user's module not on this path; the recorded
    frames are shown without it)."""
    from rig.errors import ConfigError
    from rig.sim.replay import monitor_rows, rebuild

    try:
        rebuilt = rebuild(mcap, gains_file=gains)
    except ConfigError as exc:
        if gains is not None:  # a gains file asked for: its law must be made, or the user is told
            raise
        print(f"{mcap.name}: the controller's internals are not shown: {exc}")
        return None
    for law, replay in rebuilt:
        # bit-identical commands: the internals shown are the recorded controller's
        print(f"{mcap.name} {replay.device}: {law.law} rebuilt with {law.gains_text()}; commands "
              f"{'bit-identical to' if replay.bit_identical else 'differ from'} the recording "
              f"({replay.differing} of {replay.pairs} differ, {replay.missing} unmatched)")
    return [row for _law, replay in rebuilt for row in monitor_rows(replay)]
