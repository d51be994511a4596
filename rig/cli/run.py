"""``rig run DEVICE``: the whole rig in real time, as separate processes.

The embedded bus (or the bus the flags name), the device emulator, the
controller and a passive recorder each run as their own process; this one
starts them, shows progress, stops them all cleanly (at the end, on Ctrl-C,
or when one dies, saying which and why) and prints the summary.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from rig.cli import common


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("run", help="run a controller against an emulated device, recording to MCAP",
                       description="Start the bus, the device emulator, the controller and the "
                                   "recorder as separate processes at 1 kHz; record every frame to "
                                   "MCAP; print tracking indices, loop timing and bus load.")
    p.add_argument("device", nargs="+", type=common.device_name, metavar="DEVICE",
                   help=f"which board(s): {', '.join(common.DEVICES)}, an installed plugin's "
                        "(hilrig.devices entry point) or module:attr of a DeviceSpec; several "
                        "share one bus, each with its own device and controller processes")
    p.add_argument("--controller", default=None,
                   help="control law (default: the paper's); with several devices per board: "
                        "DEVICE=LAW[,DEVICE=LAW...]")
    p.add_argument("--scenario", default=None,
                   help="reference task (default: the device's first); with several devices per "
                        "board: DEVICE=NAME[,...]")
    p.add_argument("--gains", default=None, metavar="FILE",
                   help="a gains file of `rig tune`: the controller runs its law with the tuned gains "
                        "(the law is the file's unless --controller names it; another device's or "
                        "law's is refused); with several devices per board: DEVICE=FILE[,...]")
    p.add_argument("--duration", type=common.positive_float, default=10.0,
                   help="wall-clock seconds of control (default 10)")
    p.add_argument("--out", type=Path, default=Path("logs"), help="folder for the recording (default logs/)")
    p.add_argument("--seed", type=int, default=0, help="seed of noise, disturbance, spread")
    common.add_watchdog_flag(p, "device command watchdog, 1..10000 ms (default 20)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a fault, e.g. drop:ids=0x181,rate=0.01 (repeatable; see docs/faults.md)")
    p.add_argument("--faults", type=Path, default=None, help="a TOML file of [[fault]] tables")
    p.add_argument("--view", action="store_true",
                   help="stream the run live to the Rerun viewer (127.0.0.1:9876; started if none runs)")
    p.add_argument("--view-url", default=None, metavar="URL",
                   help="stream live to this viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    p.add_argument("--view-save", type=Path, default=None, metavar="RRD",
                   help="stream live to this .rrd file instead of a viewer")
    p.add_argument("--recover-after", type=int, default=None, metavar="N",
                   help="the controller's recovery policy: ResetFault after N healthy periods while "
                        "the device is fail-safe (default: off)")
    p.add_argument("--cycle", choices=("device", "sync"), default="device",
                   help="device = the board samples on its own 1 ms clock (default); sync = a "
                        "SYNC producer sends SYNC (0x080) at 1 kHz and the board samples on each "
                        "(synchronous PDOs, CiA 301)")
    p.add_argument("--sync-producer", choices=("node", "controller"), default=None,
                   help="with --cycle sync, who sends the SYNC: node = a producer process of its "
                        "own (rig sync, SCHED_FIFO 61: a controller stall holds back commands, not "
                        "the cycle), controller = the controller, between its frames (the default)")
    p.add_argument("--configure", action=argparse.BooleanOptionalAction, default=None,
                   help="the controller configures the board by SDO first (heartbeat, watchdog, "
                        "TPDO1 transmission type; read back and checked); default: on with --cycle sync")
    p.add_argument("--verbose", action="store_true", help="show the processes' logs")
    p.add_argument("--report", type=Path, default=None,
                   help="write the processes' reports, bus statistics and problems (JSON) to this file")
    common.add_bus_flags(p)
    p.add_argument("--realtime", choices=("auto", "off"), default="auto",
                   help="SCHED_FIFO and locked memory for device and controller where permitted")
    common.add_cpu_latency_flag(p)
    return p


def _reserve(path: Path) -> bool:
    """Create ``path`` empty if nobody has (O_EXCL): the name is then this run's alone."""
    try:
        with open(path, "xb"):
            return True
    except FileExistsError:
        return False


def _folder(folder: Path) -> None:
    """The recording's folder: made if only it is missing (and said so), else an error."""
    if folder.is_dir():
        return
    if folder.exists():
        raise common.ConfigError(f"--out: {folder} is not a folder")
    if not folder.parent.is_dir():
        raise common.ConfigError(f"--out: no folder {folder.parent}; create it or give another --out")
    folder.mkdir()
    print(f"created {folder} for the recording", file=sys.stderr)


def _check_interface(name: str | None) -> None:
    """Refuse, before anything starts, an interface the rig's separate processes cannot share."""
    import can.interfaces

    if name is None:
        return
    if name == "virtual":
        raise common.ConfigError("python-can's 'virtual' bus lives inside one process, and rig run's "
                                 "bus, recorder, device and controller are separate processes: use the "
                                 "embedded bus (the default, --interface hilrig) or SocketCAN vcan")
    if name not in can.interfaces.VALID_INTERFACES:
        raise common.ConfigError(f"unknown CAN interface {name!r}; known: "
                                 f"{', '.join(sorted(can.interfaces.VALID_INTERFACES))}")


def per_board(flag: str, value: str | None, devices: list[str]) -> dict[str, str]:
    """``DEVICE=VALUE,...`` of a flag that names one board's law, scenario or gains: each board's."""
    if value is None:
        return {}
    out: dict[str, str] = {}
    for part in value.split(","):
        name, sep, item = (x.strip() for x in part.partition("="))
        if not sep or not item:
            raise common.ConfigError(f"{flag} {value!r}: with several devices name each board's, "
                                     f"e.g. {flag} {devices[-1]}=NAME (boards: {', '.join(devices)})")
        if name not in devices:
            raise common.ConfigError(f"{flag}: {name!r} is not a board of this run "
                                     f"({', '.join(devices)})")
        if name in out:
            raise common.ConfigError(f"{flag}: {name} given twice")
        out[name] = item
    return out


def _sensor_faults_by_board(texts: list[str], boards: list[tuple[str, str]], seed: int) -> dict[str, tuple[str, ...]]:
    """Each sensor fault goes to the board that senses its signal (ConfigError if none does)."""
    from rig import registry
    from firmware_sim.sensor_faults import parse_sensor_fault

    signals = {dev: list(registry.make_device(dev, scenario, seed=seed).sense()) for dev, scenario in boards}
    out: dict[str, list[str]] = {dev: [] for dev, _ in boards}
    for text in texts:
        fault = parse_sensor_fault(text)
        owners = [dev for dev, names in signals.items() if fault.signal in names]
        if not owners:
            sensed = "; ".join(f"{d}: {', '.join(n)}" for d, n in signals.items())
            raise common.ConfigError(f"sensor fault {fault.kind.value} on {fault.signal!r}: no board "
                                     f"of this run senses it ({sensed})")
        for dev in owners:
            out[dev].append(text)
    return {dev: tuple(v) for dev, v in out.items()}


def _recording_path(out: Path, name: str) -> Path:
    """A new recording file, created exclusively: two runs never write one file.

    In a folder the name carries the time, the PID and, if taken all the same, a
    number; an explicit ``.mcap`` that exists is refused.
    """
    _folder(out.parent if out.suffix == ".mcap" else out)
    if out.suffix == ".mcap":
        if not _reserve(out):
            raise common.ConfigError(f"{out} exists: give a new --out (a recording is never overwritten)")
        return out
    stem = f"{name}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    for n in range(1000):
        path = out / (f"{stem}.mcap" if n == 0 else f"{stem}-{n}.mcap")
        if _reserve(path):
            return path
    raise common.ConfigError(f"no free recording name in {out} for {stem}")


def run(args: argparse.Namespace) -> int:
    from rig import registry
    from rig.faults.specs import load_fault_file, parse_fault_flag
    from rig.realtime.conductor import Rig
    from rig.realtime.summary import format_summary, report_boards
    from rig.sim.tune import gains_text

    _check_interface(args.interface or os.environ.get("CAN_INTERFACE"))
    devices: list[str] = args.device
    if len(set(devices)) != len(devices):
        raise common.ConfigError(f"each board once: {' '.join(devices)} names one twice (one node ID per device)")
    args.watchdog_ms = common.check_watchdog_ms(args.watchdog_ms)
    common.check_cpu_latency(args.cpu_latency)
    # validate fault specs here, so a typo fails before anything starts
    from firmware_sim.sensor_faults import is_sensor_fault, load_sensor_faults, parse_sensor_fault
    sensor_texts = []
    for text in args.fault:
        if is_sensor_fault(text):
            sensor_texts.append(text)
        else:
            parse_fault_flag(text, registry.device_frame_ids())
    sensor_faults = [parse_sensor_fault(t) for t in sensor_texts]
    if args.faults is not None:
        load_fault_file(args.faults, registry.device_frame_ids())
        file_sensor_faults = load_sensor_faults(args.faults)
        if file_sensor_faults and len(devices) > 1:
            raise common.ConfigError(f"--faults {args.faults}: its sensor faults name one board's signals; "
                                     f"with several devices give them as --fault (each goes to the board "
                                     f"that senses its signal)")
        sensor_faults += file_sensor_faults
    if args.recover_after is not None and args.recover_after < 1:
        raise common.ConfigError(f"--recover-after must be >= 1 periods, got {args.recover_after}")
    if args.sync_producer is not None and args.cycle != "sync":
        raise common.ConfigError("--sync-producer needs --cycle sync (the device cycle takes no SYNC)")
    if len(devices) == 1:
        settings = _one_board(args, devices[0], sensor_faults)
    else:
        settings = _boards(args, devices, sensor_texts)
    result = Rig(settings).run()
    print(format_summary(result))
    for board in settings.boards:
        if board.gains is not None:
            print(f"tuned gains{f' {board.device}' if settings.multi else ''} ({board.gains_file}): "
                  f"{gains_text(board.gains)}")
    common.write_report(args.report, {
        "settings": {"device": settings.device if not settings.multi else list(devices),
                     "law": settings.law, "scenario": settings.scenario,
                     "duration_s": settings.duration_s, "path": str(settings.path), "cycle": settings.cycle,
                     "sync_producer": settings.sync_producer if settings.cycle == "sync" else None,
                     "bus_flags": list(settings.bus_flags), "gains": settings.gains,
                     "gains_file": None if settings.gains_file is None else str(settings.gains_file)},
        "boards": report_boards(result), "cpu_percent": result.cpu, "pids": result.pids,
        "reports": result.reports, "bus_stats": result.bus_stats, "host": result.host, "problems": result.problems,
        "wall_s": result.wall_s})
    return 0 if result.ok else 1


def _common_settings(args: argparse.Namespace) -> dict:
    """The settings every board of the run shares."""
    return dict(duration_s=args.duration, seed=args.seed, watchdog_ms=args.watchdog_ms,
                bus_flags=common.bus_flags_from_args(args), realtime=args.realtime,
                cpu_latency_us=args.cpu_latency, faults=tuple(args.fault), fault_file=args.faults,
                verbose=args.verbose, view=args.view, view_url=args.view_url, view_save=args.view_save,
                recover_after=args.recover_after, cycle=args.cycle,
                sync_producer=args.sync_producer or "controller", configure=args.configure)


def _one_board(args: argparse.Namespace, device: str, sensor_faults: list):
    from rig import registry
    from rig.realtime.conductor import RigSettings
    from firmware_sim.sensor_faults import check_sensor_signals
    from rig.sim.tune import resolve_with_gains

    gains_file = None if args.gains is None else Path(args.gains)
    law, scenario, gains = resolve_with_gains(device, args.controller, args.scenario, gains_file)
    if sensor_faults:  # a board of its own: sensing here must not change the run's noise
        check_sensor_signals(sensor_faults, device, registry.make_device(device, scenario, seed=args.seed).sense())
    path = _recording_path(args.out, f"{device}-{law}-{scenario}")
    return RigSettings(device=device, law=law, scenario=scenario, path=path, gains_file=gains_file,
                       gains=None if gains is None else gains.gains, **_common_settings(args))


def _boards(args: argparse.Namespace, devices: list[str], sensor_texts: list[str]):
    """Several boards on one bus: per-board laws, scenarios and gains; one SYNC producer node."""
    from rig.realtime.conductor import BoardSettings, RigSettings
    from rig.sim.tune import resolve_with_gains

    if args.view or args.view_url or args.view_save:
        raise common.ConfigError("--view shows one board live: with several devices run without it "
                                 "and look at the recording afterwards (rig view FILE)")
    if args.cycle == "sync" and args.sync_producer == "controller":
        raise common.ConfigError("--sync-producer controller: with several devices every controller "
                                 "would send SYNC (one SYNC producer per network); use --sync-producer node")
    if args.cycle == "sync":
        args.sync_producer = "node"
    laws, scenarios, files = (per_board(flag, value, devices) for flag, value in
                              (("--controller", args.controller), ("--scenario", args.scenario),
                               ("--gains", args.gains)))
    faults = _sensor_faults_by_board(sensor_texts, [(d, scenarios.get(d) or _first_scenario(d))
                                                    for d in devices], args.seed)
    boards = []
    for device in devices:
        gains_file = None if device not in files else Path(files[device])
        law, scenario, gains = resolve_with_gains(device, laws.get(device), scenarios.get(device), gains_file)
        boards.append(BoardSettings(device, law, scenario, gains_file,
                                    None if gains is None else gains.gains, faults[device]))
    first = boards[0]
    path = _recording_path(args.out, "+".join(devices))
    return RigSettings(device=first.device, law=first.law, scenario=first.scenario, path=path,
                       gains_file=first.gains_file, gains=first.gains, more=tuple(boards[1:]),
                       **_common_settings(args))


def _first_scenario(device: str) -> str:
    from rig import registry
    return registry.resolve(device, None, None)[1]
