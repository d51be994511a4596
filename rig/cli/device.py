"""``rig device NAME``: one device emulator alone on any bus."""

from __future__ import annotations

import argparse
from pathlib import Path

from rig.cli import common


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("device", help="run one device emulator on a bus",
                       description="Run the emulated board's firmware at 1 kHz on a bus "
                                   "(embedded by default; any python-can interface). "
                                   "It boots, sends its heartbeat and waits for an NMT start.")
    common.add_device_argument(p)
    common.add_bus_flags(p)
    p.add_argument("--node-id", type=common.node_id, default=None, help="CANopen node ID (1..127)")
    p.add_argument("--scenario", default=None, help="take the device options of this scenario")
    p.add_argument("--seed", type=int, default=0, help="seed of noise, disturbance, spread")
    common.add_watchdog_flag(p, "no valid command for this long (1..10000 ms) puts the device in "
                                "fail-safe (default 20)")
    p.add_argument("--auto-start", action="store_true", help="go operational without an NMT start")
    p.add_argument("--cycle", choices=("device", "sync"), default="device",
                   help="the cycle at boot: device = sample and send on the board's own 1 ms clock "
                        "(TPDO1 transmission type 0xFE, the default); sync = on each SYNC (0x080) "
                        "from a master (type 1); a master may change it by SDO (0x1800 sub 2)")
    p.add_argument("--duration", type=common.positive_float, default=None,
                   help="stop after this many seconds (default: until Ctrl-C)")
    p.add_argument("--quiet", action="store_true", help="do not log state changes")
    p.add_argument("--fmu", type=Path, default=None, help="with device fmu: the FMI 2.0 co-simulation FMU")
    p.add_argument("--map", type=Path, default=None, metavar="TOML",
                   help="with device fmu: which FMU variables are the sensors and commands (rig/fmu.py)")
    common.add_report_flag(p)
    common.add_fault_flags(p)
    common.add_realtime_flags(p, default_priority=60)
    return p


def run(args: argparse.Namespace) -> int:
    from rig.nodes.device import DeviceFirmware, FirmwareConfig
    from rig import registry
    from rig.realtime.loops import device_loop
    from rig.realtime.sched import leave_fifo

    if args.device == common.FMU_DEVICE:
        if args.map is None:
            raise common.ConfigError("rig device fmu needs --map (and --fmu unless the map names it)")
        from rig import fmu
        args.device = fmu.register(args.map, args.fmu).name
    log = common.Log(f"device {args.device}", args.quiet)
    args.watchdog_ms = common.check_watchdog_ms(args.watchdog_ms)
    if args.scenario is not None:
        registry.resolve(args.device, None, args.scenario)
    from firmware_sim.sensor_faults import (FaultySensors, check_sensor_signals, is_sensor_fault,
                                            load_sensor_faults, parse_sensor_fault)
    sensor_faults = [parse_sensor_fault(f) for f in args.fault if is_sensor_fault(f)]
    if args.faults is not None:
        sensor_faults += load_sensor_faults(args.faults)
    if sensor_faults:  # a board of its own: sensing here must not change the run's noise
        check_sensor_signals(sensor_faults, args.device,
                             registry.make_device(args.device, args.scenario, seed=args.seed).sense())
    dev = registry.make_device(args.device, args.scenario, seed=args.seed)
    if sensor_faults:
        dev = FaultySensors(dev, sensor_faults, seed=args.seed)
        log("sensor faults: " + ", ".join(f"{f.kind.value} {f.signal}" for f in sensor_faults))
    fw = DeviceFirmware(dev, FirmwareConfig(node_id=args.node_id, watchdog_ticks=args.watchdog_ms,
                                            auto_start=args.auto_start, cycle=args.cycle))
    node = common.open_node_bus(args, args.seed, log,
                                accept=registry.side_ids(args.device, fw.node_id)["controller"])
    with node.bus:
        log(f"node {fw.node_id} on {node.raw.channel_info}; model time {dev.dt:g} per 1 ms tick")
        rt = common.apply_realtime_from_args(args, log)
        report = device_loop(node.bus, fw, duration_s=args.duration, stop=node.stop, on_event=log)
        leave_fifo(rt)
    report.update(node.fault_report())
    if sensor_faults:
        counts = report.setdefault("faults_injected", {})
        counts.update({f"sensor-{k}": n for k, n in dev.injected.items() if n})
        report["sensor_fault_detections"] = [e for e in fw.events if "implausible" in e[1]]
    report["realtime"] = rt.summary() if rt else "off"
    t = report["timing"]
    if report["sync"]["syncs"]:
        sy = report["sync"]
        log(f"{sy['syncs']} SYNCs, interval deviation p50 {sy['deviation_p50_us']:.0f} us "
            f"p99 {sy['deviation_p99_us']:.0f} us max {sy['deviation_max_us']:.0f} us")
    log(f"stopped ({report['stopped_by']}): {t['ticks']} ticks, lateness p50 {t['late_p50_us']:.0f} us "
        f"p99 {t['late_p99_us']:.0f} us max {t['late_max_us']:.0f} us, "
        f"deadline misses {report['counters']['deadline_misses']}, "
        f"watchdog trips {report['counters']['watchdog_trips']}")
    common.write_report(args.report, report)
    return 0
