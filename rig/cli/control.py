"""``rig control NAME``: the controller alone, against an emulated or a real board."""

from __future__ import annotations

import argparse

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
    p.add_argument("--node-id", type=common.node_id, default=None, help="the device's node ID")
    p.add_argument("--duration", type=common.positive_float, default=None,
                   help="wall-clock seconds (default: the scenario's length at 1 kHz)")
    p.add_argument("--quiet", action="store_true", help="do not log events")
    common.add_report_flag(p)
    common.add_fault_flags(p)
    common.add_realtime_flags(p, default_priority=59)
    return p


def run(args: argparse.Namespace) -> int:
    from rig import registry
    from rig.control_node import ControllerConfig, ControllerNode
    from rig.metrics import tracking_indices
    from rig.runtime import StopFlag, controller_loop, series_arrays

    log = common.Log(f"control {args.device}", args.quiet)
    law, scenario = registry.resolve(args.device, args.controller, args.scenario)
    sc = registry.scenarios(args.device)[scenario]
    dt = registry.model_dt(args.device)
    duration = args.duration if args.duration is not None else sc.duration / dt / 1000.0
    node = ControllerNode(args.device, registry.make_controller(args.device, law, scenario),
                          ControllerConfig(node_id=args.node_id))
    from firmware_sim.sensor_faults import is_sensor_fault
    args.fault = [f for f in args.fault if not is_sensor_fault(f)]  # sensor faults are the device's
    specs = common.fault_specs_from_args(args)
    common.check_realtime_args(args)  # before the bus is opened
    stop = StopFlag().install()
    raw_bus = common.open_bus_from_args(args)
    bus, injector = common.wrap_faults(raw_bus, specs, 1, log)
    import time
    t0_ns = time.time_ns() - int((time.monotonic() - getattr(bus, "_t0", time.monotonic())) * 1e9)
    with bus:
        log(f"{law} on {scenario} for {duration:g} s, device node {node.proto.node_id} "
            f"on {raw_bus.channel_info}")
        rt = common.apply_realtime_from_args(args, log)
        report = controller_loop(bus, node, duration_s=duration, stop=stop, on_event=log)
    if injector is not None:
        report["faults_injected"] = injector.counts()
        report["faults_log"] = [[i.t, i.kind.value, i.frame_id, i.detail] for i in injector.log[:2000]]
        report["faults_t0_ns"] = t0_ns  # epoch ns of the injector's time 0
    report.update(law=law, scenario=scenario, realtime=rt.summary() if rt else "off")
    k, monitor, commands = series_arrays(report["series"])
    skip = sc.skip
    if k.size and skip >= k[-1] * dt:  # a run shorter than the start-up transient: index its second half
        skip = k[-1] * dt / 2
        log(f"run shorter than the scenario's {sc.skip:g} start-up skip: indices over t >= {skip:g}")
    report["indices"] = tracking_indices(args.device, k * dt, monitor, commands, skip=skip)
    report["indices_skip"] = skip
    report["series"] = None
    c = report["counters"]
    log(f"stopped ({report['stopped_by']}): {c['sensor_ok']} sensor frames, {c['commands_sent']} commands, "
        f"lost {c['sensor_lost']}, CRC errors {c['sensor_crc_errors']}, "
        f"compute p99 {report['compute_us']['p99']:.0f} us")
    for name, value in report["indices"].items():
        log(f"{name} = {value:.4g}")
    if c["sensor_ok"] == 0:
        log("no sensor frame arrived: is the device running on this bus and node?")
    common.write_report(args.report, report)
    return 0 if c["sensor_ok"] > 0 else 1
