"""``rig replay FILE``: a recording back onto a bus, or offline through a controller."""

from __future__ import annotations

import argparse
from pathlib import Path

from rig.cli import common


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("replay", help="replay a recording onto a bus or through a controller",
                       description="--onto-bus re-sends the recorded frames of one side (default: the "
                                   "device's) with their original timing, so a controller under test "
                                   "can run against a recorded device. --through-controller NAME runs "
                                   "a controller offline over the recorded sensor frames and compares "
                                   "its commands with the recorded ones.")
    p.add_argument("path", type=Path, help="the .mcap recording")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--onto-bus", action="store_true", help="send the recorded frames onto a bus")
    mode.add_argument("--through-controller", metavar="NAME", nargs="?", const="",
                      help="run this control law over the recorded frames (default: the recorded one)")
    p.add_argument("--side", choices=("device", "controller"), default="device",
                   help="with --onto-bus: whose frames to send (default device)")
    p.add_argument("--speed", type=common.positive_float, default=1.0, help="time scale of --onto-bus")
    p.add_argument("--device", choices=common.DEVICES, default=None,
                   help="the device (default: from the recording; of a recording of several boards "
                        "on one bus, the one to take: required)")
    p.add_argument("--scenario", default=None, help="with --through-controller: reference task")
    p.add_argument("--gains", type=Path, default=None, metavar="FILE",
                   help="with --through-controller: run the law with this gains file of `rig tune` "
                        "(default: the gains the recording says its controller ran)")
    common.add_bus_flags(p)
    return p


def run(args: argparse.Namespace) -> int:
    from rig.registry import side_ids
    from rig.sim.replay import (board_settings, detect_device, offline_law, onto_bus, read_frames,
                                read_settings, read_skipped, through_controller)
    from rig.realtime.loops import StopFlag

    if args.gains is not None and args.through_controller is None:
        raise common.ConfigError("--gains needs --through-controller (--onto-bus sends recorded frames)")
    if not args.path.is_file():
        raise common.ConfigError(f"no such recording: {args.path}")
    settings = board_settings(read_settings(args.path), args.device)  # of several boards, --device's
    frames = read_frames(args.path)
    device = args.device or settings.get("device") or detect_device(frames)
    if args.onto_bus:
        ids = side_ids(device)[args.side]
        stop = StopFlag().install()
        with common.open_bus_from_args(args) as bus:
            timing = onto_bus(frames, bus, ids, speed=args.speed, stop=stop)
        print(f"replayed {timing.frames} {args.side} frames of {device} onto {bus.channel_info}: "
              f"timing error p50 {timing.late_p50_us:.0f} us, p99 {timing.late_p99_us:.0f} us, "
              f"max {timing.late_max_us:.0f} us")
        return 0 if timing.frames else 1
    law = offline_law(settings, device, args.through_controller or None, args.scenario, args.gains,
                      where=f"recording {args.path}")
    result = through_controller(frames, device, law.law, law.scenario, controller=law.controller,
                                skipped=read_skipped(args.path, device))
    print(f"{device}: {result.law} on {result.scenario} over {len(frames)} recorded frames, "
          f"with {law.gains_text()}")
    print(f"  sensor frames answered: {result.pairs}, identical commands: {result.identical}, "
          f"differing: {result.differing}, unmatched: {result.missing}")
    if result.bit_identical:
        print("  bit-identical to the recording")
        return 0
    if result.first_difference:
        print(f"  first difference {result.first_difference}")
    for name, d in result.max_abs_diff.items():
        print(f"  max |difference| {name}: {d:.6g}")
    # the recorded law with the recorded gains must answer as recorded; another is expected to differ
    return 1 if law.law == settings.get("controller") and args.gains is None else 0

