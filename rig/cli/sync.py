"""``rig sync``: the SYNC producer alone, a node of its own on any bus."""

from __future__ import annotations

import argparse

from rig.cli import common


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("sync", help="send SYNC (0x080) at 1 kHz: the SYNC producer node",
                       description="Send SYNC (COB-ID 0x080, 0 bytes) every 1 ms on the bus, as a "
                                   "CANopen network's SYNC producer: boards in the SYNC cycle "
                                   "(TPDO1 transmission type 1) sample and send on each, whatever "
                                   "the controller does. Counts SYNCs another node sends.")
    common.add_bus_flags(p)
    p.add_argument("--duration", type=common.positive_float, default=None,
                   help="stop after this many seconds (default: until Ctrl-C)")
    p.add_argument("--catch-up", action=argparse.BooleanOptionalAction, default=True,
                   help="after a late wake-up send the SYNCs due at once, as the board's own clock "
                        "catches up its ticks (default); --no-catch-up: one SYNC, then the next "
                        "deadline ahead, as a hardware timer")
    p.add_argument("--quiet", action="store_true", help="do not log")
    common.add_report_flag(p)
    common.add_fault_flags(p)
    # above the device (60) and the controller (59): the clock of the cycle comes first, and
    # its work per period is one send
    common.add_realtime_flags(p, default_priority=61)
    return p


def run(args: argparse.Namespace) -> int:
    from rig.realtime.sync_producer import sync_loop
    from rig.states import SYNC_COB_ID

    log = common.Log("sync", args.quiet)
    # what it listens for: another producer's SYNC, and the commands (RPDO1) that pace a catch-up
    node = common.open_node_bus(args, 2, log, accept=[SYNC_COB_ID, (0x200, 0x780)])
    with node.bus:
        log(f"SYNC producer on {node.raw.channel_info}, 1 ms period")
        rt = common.apply_realtime_from_args(args, log)
        report = sync_loop(node.bus, duration_s=args.duration, stop=node.stop, catch_up=args.catch_up)
    report.update(node.fault_report())
    report["realtime"] = rt.summary() if rt else "off"
    t = report["timing"]
    log(f"stopped ({report['stopped_by']}): {report['syncs_sent']} SYNCs, lateness p50 "
        f"{t['late_p50_us']:.0f} us p99 {t['late_p99_us']:.0f} us max {t['late_max_us']:.0f} us, "
        f"sent a period or more late {report['late_syncs']}, periods skipped {report['missed_periods']}")
    if report["foreign_syncs"]:
        report["problem"] = (f"{report['foreign_syncs']} SYNC(s) from another producer on the bus "
                             f"(one SYNC producer per network, CiA 301)")
        log(report["problem"])
    common.write_report(args.report, report)
    return 0
