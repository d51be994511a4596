"""``rig bus serve|stats|budget``: the embedded bus's server, its counters, the load budget."""

from __future__ import annotations

import argparse
import json
import os
import sys

from rig.bus.open import bitrate_arg

_SERVE_HELP = ("Serve one channel of the embedded CAN bus in the foreground until Ctrl-C. "
               "(Not needed: the first node to open a channel starts a server that exits "
               "after the last node leaves.)")


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser("bus", help="the embedded bus: serve, stats; bus load budget",
                              description="The embedded CAN bus (python-can interface "
                                          "'hilrig') and the bus load budget.")
    sub = p.add_subparsers(dest="bus_command", metavar="{serve,stats,budget}")
    sub.required = True

    s = sub.add_parser("serve", help="run an embedded bus server in the foreground",
                       description=_SERVE_HELP)
    s.add_argument("--channel", default="rig0", help="bus name (default rig0)")
    _add_rate_flags(s)
    s.add_argument("--bus-timing", dest="timing", choices=("bitrate", "ideal"), default="bitrate",
                   help="frames hold the bus for their bit time (default) or arrive at once")
    # HILRIG_BUS_RELAY=1: the auto-started server of `rig run` relays too (bench_rig's relay rows)
    s.add_argument("--relay", action="store_true", default=bool(os.environ.get("HILRIG_BUS_RELAY")),
                   help="pass every frame through the server instead of node to node "
                        "(slower: two more process wake-ups per frame; for comparison)")
    from rig.cli.common import add_realtime_flags
    # with --relay in bitrate timing the server relays every frame of the loop: it outranks the
    # device (60) and the controller (59); node to node it is off the loop's path (nice 10)
    add_realtime_flags(s, default_priority=61)

    t = sub.add_parser("stats", help="bus load, frame counts and errors of a running bus",
                       description="Bus load (recent window and since start), frame counts "
                                   "per ID and error counts of a running embedded bus.")
    t.add_argument("--channel", default="rig0", help="bus name (default rig0)")
    t.add_argument("--json", action="store_true", help="print the raw counters as JSON")

    b = sub.add_parser("budget", help="worst-case bus load of all devices at 1 kHz",
                       description="Worst-case load (worst-case bit stuffing) of the rig's "
                                   "cyclic frames on one bus.")
    _add_rate_flags(b)
    return p


def _add_rate_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bitrate", type=bitrate_arg, default=1_000_000,
                   help="arbitration bitrate, bit/s (default 1000000)")
    p.add_argument("--fd", action="store_true", help="CAN FD")
    p.add_argument("--data-bitrate", type=bitrate_arg, default=None,
                   help="CAN FD data-phase bitrate, bit/s (default: the bitrate)")


def run(args: argparse.Namespace) -> int:
    return {"serve": _serve, "stats": _stats, "budget": _budget}[args.bus_command](args)


def _serve(args: argparse.Namespace) -> int:
    from rig.bus.embedded import wire
    from rig.bus.embedded.server import BusServer, run_server
    from rig.cli.common import Log, apply_realtime_from_args, check_realtime_args
    from rig.errors import ConfigError
    if args.data_bitrate and not args.fd:
        raise ConfigError(f"--data-bitrate {args.data_bitrate} needs --fd")
    check_realtime_args(args)  # before the server takes the channel
    server = BusServer(args.channel, bitrate=args.bitrate, data_bitrate=args.data_bitrate,
                       fd=args.fd, timing=args.timing, direct_delivery=not args.relay)
    print(f"serving embedded bus {server.channel!r} at {server.bitrate} bit/s"
          f"{f' (FD data {server.data_bitrate} bit/s)' if server.fd else ''}, {args.timing} "
          f"timing, on {wire.socket_path(server.channel)}; Ctrl-C to stop", file=sys.stderr,
          flush=True)
    if server.direct:  # the nodes deliver to each other; the server only counts, in batches
        Log("bus")("nodes deliver frames directly; the server counts them "
                   "at low priority (nice 10)")
        if args.cpu_latency is not None:  # system-wide: it helps the nodes, whoever holds it
            from rig.realtime.sched import apply_realtime
            report = apply_realtime(priority=None, lock_memory=False, freeze_gc=False,
                                    cpu_latency_us=args.cpu_latency)
            Log("bus")(f"real-time: {report.summary()}")
    else:
        apply_realtime_from_args(args, Log("bus"))
    try:
        run_server(server)
    except KeyboardInterrupt:
        pass
    print(f"stopped after {server.frames} frames", file=sys.stderr)
    return 0


def format_stats(st: dict) -> str:
    """A readable table of :func:`rig.bus.stats` output."""
    fd = f", FD data {st['data_bitrate']} bit/s" if st["fd"] else ""
    how = " (node to node)" if st.get("delivery") == "direct" else ""
    lines = [f"channel {st['channel']}: {st['bitrate']} bit/s{fd}, {st['timing']} timing{how}, "
             f"{st['nodes']} node(s), up {st['uptime_s']:.1f} s",
             f"  bus load  last {st['window_s']:g} s: {100 * st['load_window']:6.2f} %   "
             f"since start: {100 * st['load_total']:6.2f} %",
             f"  frames    {st['frames']}   waiting: {st['pending']}",
             "  errors    " + "  ".join(f"{k} {v}" for k, v in st["errors"].items())]
    if st.get("rx_overruns_by_pid"):  # the readers that lost frames (a full receive FIFO)
        lines.append("  overruns  " + "  ".join(
            f"pid {pid}{' (server)' if int(pid) == st.get('server_pid') else ''}: {n}"
            for pid, n in st["rx_overruns_by_pid"].items()))
    holder = st.get("lock_holder")
    if holder:  # held across samples 8 ms apart: no send's hold, a member stopped or stuck in one
        pid = holder["pid"]
        lines.append(f"  lock      held by pid {pid} ({holder['comm']}), {holder['what']} ({holder['state']}): "
                     f"every member waits for it" + (f"; continue it (kill -CONT {pid}) or end it"
                                                      if holder["state"] in "Tt" else ""))
    if st["per_id"]:
        lines.append("  ID          frames")
        lines += [f"  {key:<10} {n:>7}" for key, n in st["per_id"].items()]
    return "\n".join(lines)


def _stats(args: argparse.Namespace) -> int:
    from rig.bus import stats
    st = stats(args.channel)
    print(json.dumps(st, indent=1) if args.json else format_stats(st))
    return 0


def _budget(args: argparse.Namespace) -> int:
    from rig.protocol.budget import bus_budget  # another part's module: load it only here
    print(bus_budget(bitrate=args.bitrate, fd=args.fd, data_bitrate=args.data_bitrate).format())
    return 0
