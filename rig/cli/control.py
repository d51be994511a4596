"""``rig control NAME``: the controller alone, against an emulated or a real board."""

from __future__ import annotations

import argparse
from pathlib import Path

from rig.cli import common


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("control", help="run a controller against a device on a bus",
                       description="Run a control law behind the board's frame protocol: it starts "
                                   "the device (NMT), answers each sensor frame with a command and "
                                   "reports tracking indices at the end. Point it at real hardware "
                                   "with the bus flags alone.")
    common.add_device_argument(p)
    common.add_bus_flags(p)
    p.add_argument("--controller", default=None, help="control law (default: the paper's)")
    p.add_argument("--scenario", default=None, help="reference task (default: the device's first)")
    p.add_argument("--gains", type=Path, default=None, metavar="FILE",
                   help="a gains file of `rig tune`: the law runs with its tuned gains (the law is "
                        "the file's unless --controller names it; another device's or law's is refused)")
    p.add_argument("--node-id", type=common.node_id, default=None, help="the device's node ID")
    p.add_argument("--duration", type=common.positive_float, default=None,
                   help="wall-clock seconds (default: the scenario's length at 1 kHz)")
    p.add_argument("--recover-after", type=int, default=None, metavar="N",
                   help="recovery policy: when the device is fail-safe, send ResetFault after N "
                        "healthy periods (answered sensor frames) in a row, and again after every "
                        "further N while it stays fail-safe (default: never; a fail-safe board stays so)")
    p.add_argument("--cycle", choices=("device", "sync"), default="device",
                   help="device = answer the board's own 1 ms cycle (default); sync = the board "
                        "samples on each SYNC (0x080), sent by this node at 1 kHz unless "
                        "--no-produce-sync")
    p.add_argument("--produce-sync", action=argparse.BooleanOptionalAction, default=None,
                   help="with --cycle sync: this node sends the SYNC (default); --no-produce-sync: "
                        "another node does (rig sync, a PLC) and this one answers each sensor frame")
    p.add_argument("--configure", action=argparse.BooleanOptionalAction, default=None,
                   help="act as the CANopen master: set the board's heartbeat time (0x1017), "
                        "watchdog (0x2000) and TPDO1 transmission type (0x1800 sub 2) by SDO, read "
                        "each back and check it, then start it (default: on with --cycle sync)")
    p.add_argument("--heartbeat-ms", type=int, default=None,
                   help="with --configure: the board's heartbeat time to set (default: the EDS's)")
    p.add_argument("--watchdog-ms", type=int, default=None,
                   help="with --configure: the board's watchdog time to set (default: the EDS's)")
    p.add_argument("--quiet", action="store_true", help="do not log events")
    common.add_report_flag(p)
    common.add_fault_flags(p)
    common.add_realtime_flags(p, default_priority=59)
    return p


def run(args: argparse.Namespace) -> int:
    from rig import registry
    from rig.nodes.controller import ControllerConfig, ControllerNode
    from rig.metrics import RunningIndices
    from rig.realtime.loops import controller_loop
    from rig.realtime.sched import leave_fifo
    from rig.sim.tune import gains_text, resolve_with_gains, tuned_controller

    log = common.Log(f"control {args.device}", args.quiet)
    law, scenario, gains = resolve_with_gains(args.device, args.controller, args.scenario, args.gains)
    sc = registry.scenarios(args.device)[scenario]
    dt = registry.model_dt(args.device)
    duration = args.duration if args.duration is not None else sc.duration / dt / 1000.0
    configure = args.cycle == "sync" if args.configure is None else args.configure
    if args.produce_sync and args.cycle != "sync":
        raise common.ConfigError("--produce-sync needs --cycle sync (the device cycle takes no SYNC)")
    produce_sync = args.cycle == "sync" and args.produce_sync is not False
    if args.watchdog_ms is not None:
        args.watchdog_ms = common.check_watchdog_ms(args.watchdog_ms)
    if args.heartbeat_ms is not None and not 0 <= args.heartbeat_ms <= 65535:
        raise common.ConfigError(f"--heartbeat-ms must be 0..65535, got {args.heartbeat_ms}")
    law_object = (registry.make_controller(args.device, law, scenario) if gains is None
                  else tuned_controller(args.device, law, scenario, gains.gains))
    node = ControllerNode(args.device, law_object,
                          ControllerConfig(node_id=args.node_id, recover_after=args.recover_after,
                                           cycle=args.cycle, configure=configure,
                                           heartbeat_ms=args.heartbeat_ms, watchdog_ms=args.watchdog_ms))
    indices = RunningIndices(args.device, dt, sc.skip)
    nb = common.open_node_bus(args, 1, log, accept=registry.side_ids(args.device, node.proto.node_id)["device"])
    injected = list(args.fault) + ([str(args.faults)] if args.faults is not None else [])
    with nb.bus:
        log(f"{law} on {scenario} for {duration:g} s, device node {node.proto.node_id} "
            f"on {nb.raw.channel_info}")
        if gains is not None:
            log(f"tuned gains from {args.gains}: {gains_text(gains.gains)}")
        rt = common.apply_realtime_from_args(args, log)
        report = controller_loop(nb.bus, node, duration_s=duration, stop=nb.stop, indices=indices,
                                 on_event=log, produce_sync=produce_sync)
        leave_fifo(rt)
    report.update(nb.fault_report())
    report.update(law=law, scenario=scenario, realtime=rt.summary() if rt else "off")
    if gains is not None:
        report.update(gains=gains.gains, gains_file=str(args.gains))
    report["indices"], skip = indices.result()
    if skip != sc.skip:
        log(f"run shorter than the scenario's {sc.skip:g} start-up skip: indices over t >= {skip:g}")
    report["indices_skip"] = skip
    c = report["counters"]
    log(f"stopped ({report['stopped_by']}): {c['sensor_ok']} sensor frames, {c['commands_sent']} commands, "
        f"lost {c['sensor_lost']}, CRC errors {c['sensor_crc_errors']}, "
        f"compute p99 {report['compute_us']['p99']:.0f} us")
    for name, value in report["indices"].items():
        log(f"{name} = {value:.4g}")
    if c["sensor_skipped"]:
        log(f"skipped {c['sensor_skipped']} stale sensor frames (a newer one was queued, or older "
            f"than {report['max_age_us']:.0f} us): no command for them")
    if node.config_error:
        report["problem"] = node.config_error
        log(report["problem"])
    elif c["sensor_ok"] == 0:
        report["problem"] = _nothing_arrived(report, injected)
        log(report["problem"])
    common.write_report(args.report, report)
    return 0 if c["sensor_ok"] > 0 else 1


def _nothing_arrived(report: dict, faults: list[str]) -> str:
    """Why no sensor frame was taken, as far as this node can tell."""
    beats = report["counters"]["heartbeats"]
    if faults:
        return (f"no sensor frame arrived: the loss was injected ({', '.join(faults)}); "
                f"{beats} device heartbeats were seen")
    if beats:
        return f"no sensor frame arrived, though {beats} device heartbeats did: the sensor frames are lost"
    return "no sensor frame arrived: is the device running on this bus and node?"
