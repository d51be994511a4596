"""``python -m rig.cli.live DEVICE [bus flags] (--connect URL | --save FILE.rrd)``: the live view's process.

``rig run --view`` starts it; it streams what :mod:`rig.viewing.live` makes of the bus to a
Rerun viewer or an .rrd file.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path

from rig.lean import keep_mf4_out

if __name__ == "__main__":  # this process writes no MF4
    keep_mf4_out()

from rig.viewing.live import LiveView, stream, viewer_url  # noqa: E402


def _parser() -> argparse.ArgumentParser:
    from rig.cli import common

    p = argparse.ArgumentParser(prog="python -m rig.cli.live", description=__doc__.split("\n\n")[0])
    common.add_device_argument(p)
    p.add_argument("--node-id", type=common.node_id, default=None)
    common.add_bus_flags(p)
    sink = p.add_mutually_exclusive_group(required=True)
    sink.add_argument("--connect", metavar="URL", help="stream to this viewer, e.g. " + viewer_url())
    sink.add_argument("--save", type=Path, metavar="RRD", help="stream to this .rrd file")
    p.add_argument("--controller", default=None, help="run this law offline for /tracking")
    p.add_argument("--scenario", default=None)
    p.add_argument("--gains", type=Path, default=None, metavar="FILE",
                   help="run the law with this gains file of `rig tune` (the law is the file's unless "
                        "--controller names it; another device's or law's is refused)")
    p.add_argument("--rate", type=common.positive_float, default=200.0,
                   help="rows per second per frame ID at most (default 200)")
    p.add_argument("--flush", type=common.positive_float, default=0.1,
                   help="seconds between sends (default 0.1)")
    p.add_argument("--recording-id", default=None, help="Rerun recording ID (default: a new one)")
    p.add_argument("--ready", type=Path, default=None, help="touch this file once subscribed")
    common.add_report_flag(p)
    return p


def main(argv: list[str] | None = None) -> int:
    import rerun as rr

    from rig.cli import common

    args = _parser().parse_args(argv)
    try:
        law, scenario, controller = _law(args)
    except common.ConfigError as exc:  # one line, as rig's own commands print it
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())  # the loop ends within one flush period
    rec = rr.RecordingStream("hilrig", recording_id=args.recording_id)
    bus = common.open_bus_from_args(args)
    view = LiveView(rec, args.device, node_id=args.node_id, law=law, scenario=scenario, rate_hz=args.rate,
                    bitrate=float(getattr(args, "bitrate", None) or 1_000_000), controller=controller)
    if args.save is not None:
        rec.save(str(args.save), default_blueprint=view.blueprint())
    else:
        rec.connect_grpc(args.connect)
        # active, not just the default: a viewer already showing another device's layout
        # (of an earlier run, same application ID) keeps it for a new default
        rec.send_blueprint(view.blueprint(), make_active=True, make_default=True)
    cpu_before = time.process_time()  # CPU time of the whole process so far (imports, setup)
    try:
        stream(bus, view, stop, flush_s=args.flush,
               on_ready=None if args.ready is None else args.ready.touch)
    finally:
        bus.shutdown()
        cpu = time.process_time()
        # the report first: a viewer that went away must not cost it (flush waits for the viewer)
        common.write_report(args.report, {**view.report(), "cpu_s": cpu, "cpu_stream_s": cpu - cpu_before})
        rec.flush(timeout_sec=2.0)
        rec.disconnect()
    print(json.dumps(view.report()["rows"]))
    return 0


def _law(args: argparse.Namespace) -> tuple[str | None, str | None, object | None]:
    """The law run offline for /tracking: --controller's, or the gains file's with its gains."""
    if args.gains is None:
        return args.controller, args.scenario, None
    from rig.sim.tune import resolve_with_gains, tuned_controller

    law, scenario, gains = resolve_with_gains(args.device, args.controller, args.scenario, args.gains)
    return law, scenario, tuned_controller(args.device, law, scenario, gains.gains)


if __name__ == "__main__":
    raise SystemExit(main())
