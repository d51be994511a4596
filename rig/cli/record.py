"""``rig record``: a passive recorder on any bus, every frame to MCAP."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from rig.cli import common
from rig.realtime import interrupts


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "record", help="record every frame on a bus to MCAP (passive, never sends)",
        description="A passive bus node like candump: records every frame it sees with its bus "
                    "timestamp to MCAP (raw frames, decoded signals, rig events, timing "
                    "statistics; protobuf). Crash-safe: the file is flushed every 100 ms. "
                    "Rig events may be fed as JSON lines on stdin (--events-stdin).")
    common.add_bus_flags(p)
    p.add_argument("--out", type=Path, default=None,
                   help="the .mcap file to write (default logs/record-<time>.mcap)")
    p.add_argument("--devices", default="hydraulic,gyro,electrostatic",
                   help="devices whose frames are decoded, NAME[:NODE_ID],... "
                        "(default: all three at their default node IDs)")
    p.add_argument("--duration", type=common.positive_float, default=None,
                   help="stop after this many seconds (default: until Ctrl-C or SIGTERM)")
    p.add_argument("--window", type=common.positive_float, default=1.0,
                   help="seconds per timing-statistics window (default 1)")
    p.add_argument("--events-stdin", action="store_true",
                   help='read rig events as JSON lines on stdin ({"kind": ..., "text": ...}); '
                        'a "stop" event ends the recording')
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--priority", type=int, default=None, metavar="N",
                   help="run at SCHED_FIFO priority N (1..99) where permitted, so that busy "
                        "SCHED_OTHER neighbours cannot starve it (it sleeps between batches of "
                        "frames); rig run uses 10, below its loops (default: SCHED_OTHER)")
    common.add_report_flag(p)
    return p


def _realtime(priority: int | None) -> dict | None:
    """SCHED_FIFO at ``priority`` (None: none); the GC stays on: the recorder allocates per frame."""
    if priority is None:
        return None
    from rig.realtime.sched import apply_realtime
    report = apply_realtime(priority=priority, lock_memory=False, freeze_gc=False)
    if report.notes:
        print(f"recorder: {report.summary()}", file=sys.stderr)
    return {"fifo_priority": report.fifo_priority, "notes": report.notes}


def _default_out() -> Path:
    import time
    return Path("logs") / time.strftime("record-%Y%m%d-%H%M%S.mcap")


def run(args: argparse.Namespace) -> int:
    from rig.recording.node import record
    from rig.recording.signals import parse_devices

    devices = parse_devices(args.devices)  # fail on a bad name before opening the bus
    if args.priority is not None and not 1 <= args.priority <= 99:
        raise common.ConfigError(f"--priority must be 1..99, got {args.priority}")
    out = args.out or _default_out()
    if out.suffix.lower() != ".mcap":
        raise common.ConfigError(f"--out must name a .mcap file, got {out}")
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()  # the loop ends within one receive timeout and closes the file

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    if interrupts.taken:  # a Ctrl-C before this whose KeyboardInterrupt was dropped
        stop.set()
    bus = common.open_bus_from_args(args)
    realtime = _realtime(args.priority)
    bitrate = float(getattr(args, "bitrate", None) or 1_000_000)
    progress = None if args.quiet or not sys.stderr.isatty() else _progress
    try:
        summary = record(bus, out, devices=devices, stop_event=stop, duration=args.duration,
                         events_in=sys.stdin if args.events_stdin else None, bitrate=bitrate,
                         data_bitrate=getattr(args, "data_bitrate", None),
                         window_s=args.window, settings={"bus": vars_bus(args)},
                         on_window=progress)
    finally:
        bus.shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)
    if progress:
        print(file=sys.stderr)
    print(f"frames seen     {summary.frames_seen}")
    print(f"frames written  {summary.frames_written}")
    print(f"decoded         {summary.decoded} ({summary.decode_errors} did not decode)")
    print(f"events          {summary.events}")
    if summary.kernel_drops is not None:  # SocketCAN: frames its socket queue could not hold
        print(f"kernel drops    {summary.kernel_drops}")
    print(f"seconds         {summary.seconds:.1f}")
    print(f"file            {summary.path}")
    common.write_report(args.report, {"role": "recorder", **summary.__dict__, "realtime": realtime})
    return 0


def vars_bus(args: argparse.Namespace) -> dict:
    """The bus settings of the command line, for the recording's metadata."""
    return {k: getattr(args, k) for k in ("interface", "channel", "bitrate", "fd",
                                          "data_bitrate", "timing")
            if getattr(args, k, None) is not None}


def _progress(summary) -> None:
    print(f"\r{summary.seconds:7.1f} s  {summary.frames_written} frames", end="",
          file=sys.stderr, flush=True)
