"""Options shared by the subcommands: bus flags, real-time flags, value types."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Iterable

from rig.errors import ConfigError
from rig.devices import BUILTIN_NAMES as DEVICES


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


WATCHDOG_MS_RANGE = (1, 10_000)


def add_watchdog_flag(parser: argparse.ArgumentParser, help: str) -> None:
    parser.add_argument("--watchdog-ms", type=float, default=20, help=help)


def check_watchdog_ms(value: float) -> int:
    """The command watchdog in whole ms, 1..10000 (a larger one is no watchdog at all)."""
    lo, hi = WATCHDOG_MS_RANGE
    if not lo <= value <= hi or value != int(value):
        raise ConfigError(f"--watchdog-ms must be a whole {lo}..{hi} ms, got {value:g}")
    return int(value)


def node_id(text: str) -> int:
    try:
        value = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 1 <= value <= 127:
        raise argparse.ArgumentTypeError(f"a CANopen node ID is 1..127, got {value}")
    return value


def add_device_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("device", type=device_name,
                        help=f"which board: {', '.join(DEVICES)}, an installed plugin's "
                             "(hilrig.devices entry point) or module:attr of a DeviceSpec")


FMU_DEVICE = "fmu"


def device_name(text: str) -> str:
    """A known device's name (``module:attr`` loads and registers the spec it names)."""
    from rig import devices
    if text == FMU_DEVICE:
        return text  # `rig device fmu`: its spec comes from --fmu and --map (rig.fmu)
    try:
        return devices.get(text).name
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_bus_flags(parser: argparse.ArgumentParser) -> None:
    from rig.bus import add_bus_arguments
    add_bus_arguments(parser)


def open_bus_from_args(args: argparse.Namespace, **extra: Any):
    from rig.bus import bus_kwargs_from_args, open_bus
    kwargs = bus_kwargs_from_args(args)
    kwargs.update(extra)
    return open_bus(**kwargs)


def add_realtime_flags(parser: argparse.ArgumentParser, default_priority: int) -> None:
    group = parser.add_argument_group("real-time")
    group.add_argument("--realtime", choices=("auto", "off"), default="auto",
                       help="ask for SCHED_FIFO, locked memory and a frozen GC where permitted "
                            "(default: auto)")
    group.add_argument("--priority", type=int, default=default_priority,
                       help=f"SCHED_FIFO priority 1..99 (default {default_priority})")
    group.add_argument("--cpu", type=int, action="append", default=None,
                       help="pin to this CPU (repeatable)")
    add_cpu_latency_flag(group)


def add_cpu_latency_flag(parser: Any) -> None:
    parser.add_argument("--cpu-latency", type=int, default=None, metavar="US",
                        help="hold a CPU wake-up latency target (PM QoS, as cyclictest does "
                             "with 0): idle CPUs then poll instead of halting, so ticks wake "
                             "sooner but the host sees those CPUs busy (default: none)")


def check_cpu_latency(value: int | None) -> None:
    if value is not None and value < 0:
        raise ConfigError(f"--cpu-latency must be >= 0 us, got {value}")


def check_realtime_args(args: argparse.Namespace) -> None:
    """ConfigError for a real-time flag out of range (checked before anything starts)."""
    if args.realtime != "off" and not 1 <= args.priority <= 99:
        raise ConfigError(f"--priority must be 1..99, got {args.priority}")
    check_cpu_latency(args.cpu_latency)


def apply_realtime_from_args(args: argparse.Namespace, log) -> Any:
    from rig.realtime.sched import apply_realtime
    check_realtime_args(args)
    if args.realtime == "off":
        from rig.bus.embedded import ceiling
        ceiling.set_priority(0)  # no SCHED_FIFO at all: nor the bus lock's ceiling
        return None
    report = apply_realtime(priority=args.priority, cpus=tuple(args.cpu) if args.cpu else None,
                            cpu_latency_us=args.cpu_latency)
    log(f"real-time: {report.summary()}")
    return report


def add_report_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--report", type=Path, default=None,
                        help="write the end-of-run report (JSON) to this file")


def write_report(path: Path | None, report: dict) -> None:
    if path is None:
        return
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(report, default=float))
    tmp.replace(path)


class Log:
    """State changes to stderr, stamped with seconds since start."""

    def __init__(self, name: str, quiet: bool = False) -> None:
        self.name = name
        self.quiet = quiet
        self.t0 = time.monotonic()

    def __call__(self, text: str) -> None:
        if not self.quiet:
            print(f"[{time.monotonic() - self.t0:8.3f}] {self.name}: {text}", file=sys.stderr,
                  flush=True)


_BUS_VALUE_FLAGS = {"interface": "--interface", "channel": "--channel", "bitrate": "--bitrate",
                    "data_bitrate": "--data-bitrate", "timing": "--bus-timing", "config": "--config"}


def bus_flags_from_args(args: argparse.Namespace) -> tuple[str, ...]:
    """The bus flags as given, to hand the same bus to child processes."""
    out: list[str] = []
    for name, flag in _BUS_VALUE_FLAGS.items():
        value = getattr(args, name, None)
        if value is not None:
            out += [flag, str(value)]
    if getattr(args, "fd", False):
        out.append("--fd")
    return tuple(out)


def add_fault_flags(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("fault injection (on the frames this process sends)")
    group.add_argument("--fault", action="append", default=[], metavar="SPEC",
                       help="KIND[:key=value,...], e.g. drop:ids=0x181,rate=0.01 (repeatable; "
                            "kinds: drop delay duplicate corrupt reorder babble bus-off)")
    group.add_argument("--faults", type=Path, default=None, metavar="FILE",
                       help="a TOML file of [[fault]] tables")


def fault_specs_from_args(args: argparse.Namespace) -> list:
    from rig.faults.specs import load_fault_file, parse_fault_flag
    from rig.registry import device_frame_ids
    ids = device_frame_ids()
    specs = [parse_fault_flag(text, ids) for text in getattr(args, "fault", [])]
    if getattr(args, "faults", None) is not None:
        specs += load_fault_file(args.faults, ids)
    return specs


def wrap_faults(bus, specs: list, seed: int, log):
    """The bus itself, or a :class:`rig.faults.bus.FaultBus` over it when faults are asked for."""
    if not specs:
        return bus, None
    from rig.faults.bus import FaultBus
    from rig.faults.specs import FaultInjector
    injector = FaultInjector(specs, seed=seed)
    log(f"injecting {len(specs)} fault(s): " + ", ".join(s.kind.value for s in specs))
    return FaultBus(bus, tx=injector), injector


def fault_t0_ns(bus) -> int:
    """Epoch ns of a fault bus's time 0, from which its injector's log counts (now for a plain bus)."""
    return time.time_ns() - int((time.monotonic() - getattr(bus, "_t0", time.monotonic())) * 1e9)


class NodeBus:
    """A node's bus as ``rig device``, ``rig control`` and ``rig sync`` open it (see :func:`open_node_bus`)."""

    def __init__(self, raw: Any, bus: Any, injector: Any, t0_ns: int, stop: Any) -> None:
        self.raw, self.bus, self.injector, self.t0_ns, self.stop = raw, bus, injector, t0_ns, stop

    def fault_report(self) -> dict:
        return {} if self.injector is None else fault_report(self.injector, self.t0_ns)


NATIVE_FILTERS = ("EmbeddedBus", "SocketcanBus")  # python-can buses that filter before recv


def open_node_bus(args: argparse.Namespace, seed: int, log,
                  accept: Iterable[int | tuple[int, int]] | None = None) -> NodeBus:
    """The node's bus faults parsed (the sensor faults are the device's: the caller takes those first),
    the real-time flags checked before the bus is opened, the stop signals installed, the bus opened
    with ``accept`` as its acceptance filter (standard IDs, or (ID, mask); None: every frame) and wrapped in its
    faults.  A filter is what a board's CAN controller has: on a bus of several boards a node then
    never wakes for another board's frames (SocketCAN filters in the kernel, the embedded bus in
    its bitrate timeline)."""
    from firmware_sim.sensor_faults import is_sensor_fault
    from rig.realtime.loops import StopFlag
    args.fault = [f for f in args.fault if not is_sensor_fault(f)]
    specs = fault_specs_from_args(args)
    check_realtime_args(args)
    stop = StopFlag().install()
    raw = open_bus_from_args(args)
    # only where the bus filters before recv (the kernel, the embedded bus): python-can's
    # software filter returns None from recv(timeout=0) on a refused frame, and a board's
    # tick drains its queue with exactly that call
    if accept is not None and type(raw).__name__ in NATIVE_FILTERS:
        raw.set_filters([{"can_id": i, "can_mask": m, "extended": False}
                         for i, m in sorted(a if isinstance(a, tuple) else (a, 0x7FF) for a in accept)])
    bus, injector = wrap_faults(raw, specs, seed, log)
    return NodeBus(raw, bus, injector, fault_t0_ns(bus), stop)


def fault_report(injector, t0_ns: int) -> dict:
    """What a node's report says of the faults it injected (``rig run`` puts the log in the recording)."""
    return {"faults_injected": injector.counts(),
            "faults_log": [[i.t, i.kind.value, i.frame_id, i.detail] for i in injector.log[:2000]],
            "faults_t0_ns": t0_ns}
