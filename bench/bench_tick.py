"""Per-part cost of one 1 ms tick of the device's and the controller's path, each device.

    python bench/bench_tick.py [--ticks 3000] [--rounds 5] [--devices hydraulic,gyro,...]
    python bench/bench_tick.py --compare OTHER_TREE   # the same, OTHER_TREE's code alternating

One process runs a board (``DeviceFirmware`` with its emulated ``Device``) and its
controller (``ControllerNode`` with the device's paper law) over two nodes of the
embedded bus in ``ideal`` timing (an in-process pair: each send writes into the
other node's FIFO, each receive reads it, with no process wake-up in between).
One tick is what ``device_loop`` and ``controller_loop`` do for it: the board's
tick and its frames sent, the controller taking every frame and answering the
sensor frame (law, monitor, running indices), the command sent and taken by
the board.

Parts (exclusive time per tick, from wrappers this script puts on the parts'
entry points for the instrumented run only, the wrappers' own cost calibrated
on a no-op and taken off), each scaled by the uninstrumented tick over the
instrumented one: :data:`PARTS`.  ``encode`` includes the E2E CRC it
writes; ``e2e`` is the receivers' checks; ``message`` is ``can.Message``'s
constructor; ``rest`` is what no wrapper covers (this loop, the frame
iteration).  ``total`` is the whole tick of an uninstrumented run, timed
with ``perf_counter_ns``.  Every figure is the median over the round's ticks
(each part's from its time in each tick; they need not add up to the total's);
``total mean`` shows how much preempted ticks weigh.

The machine is shared and noisy: every round times a fixed reference,
``baseline`` (1000 calls of an empty Python function), right before each
device, and every part is also given as a ratio to the baseline of its own
round; the tables are medians over rounds, devices rotated each round.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402  (the per-part timer; puts the checkout whose code runs on sys.path)
import rig  # noqa: E402

PARTS = ("plant", "sensing", "plausibility", "encode", "decode", "e2e", "firmware", "message",
         "node", "law", "indices", "bus send", "bus recv", "rest")
DEVICES = ("hydraulic", "gyro", "electrostatic")
RECV_S = 2.0  # a frame written in this process is in the FIFO already: only a broken bus waits


def _empty(*_args: object, **_kwargs: object) -> None:
    return None


def baseline_us(calls: int = 1000, repeat: int = 21) -> float:
    """us per ``calls`` calls of an empty function: the median of ``repeat`` timings."""
    clock, f, rng = time.perf_counter_ns, _empty, range(calls)
    out = []
    for _ in range(repeat):
        t0 = clock()
        for _ in rng:
            f()
        out.append((clock() - t0) / 1e3)
    return statistics.median(out)


class Pair:
    """A board and its controller on two in-process nodes of the embedded bus (ideal timing)."""

    def __init__(self, device: str, channel: str) -> None:
        from rig import registry
        from rig.bus.embedded.client import EmbeddedBus
        from rig.metrics import RunningIndices
        from rig.nodes.controller import ControllerConfig, ControllerNode
        from rig.nodes.device import DeviceFirmware, FirmwareConfig
        law, scenario = registry.resolve(device, None, None)
        self.device, self.law = device, law
        self.fw = DeviceFirmware(registry.make_device(device, scenario), FirmwareConfig())
        self.node = ControllerNode(device, registry.make_controller(device, law, scenario),
                                   ControllerConfig(node_id=self.fw.node_id))
        sc = registry.scenarios(device)[scenario]
        self.indices = RunningIndices(device, registry.model_dt(device), sc.skip)
        self.dev_bus = EmbeddedBus(channel, timing="ideal", linger=0.3)
        self.ctl_bus = EmbeddedBus(channel, timing="ideal", linger=0.3)
        self.sensors_id = self.fw.proto.sensors.frame_id
        self.cmd_id = self.fw.proto.command.frame_id
        for frame in self.node.start():
            self.ctl_bus.send(frame)
        self._pending = 0  # frames sent by the controller, not yet taken by the board

    def close(self) -> None:
        self.dev_bus.shutdown()
        self.ctl_bus.shutdown()

    def _recv(self, bus) -> object:
        msg = bus.recv(timeout=RECV_S)
        if msg is None:
            raise RuntimeError(f"{self.device}: a frame sent in this process did not arrive")
        return msg

    def tick(self) -> None:
        """One tick of both loops (the order of device_loop and controller_loop)."""
        fw, node, dev_bus, ctl_bus = self.fw, self.node, self.dev_bus, self.ctl_bus
        while self._pending:  # the board takes what the controller sent
            fw.on_message(self._recv(dev_bus))
            self._pending -= 1
            for frame in fw.drain():
                dev_bus.send(frame)
        frames = fw.tick()
        for frame in frames:
            dev_bus.send(frame)
        for _ in frames:  # the controller takes every frame, answers the sensor frame
            msg = self._recv(ctl_bus)
            k_before = node.k
            replies = node.on_message(msg, now=time.perf_counter())
            for reply in replies:
                ctl_bus.send(reply)
                self._pending += 1
            if replies and msg.arbitration_id == self.sensors_id and node.k != k_before:
                self.indices.add(node.k, node.controller.monitor(), node.last_command or {})
        node.poll(time.perf_counter())


def _patches(device: str) -> list[tuple[object, str, str]]:
    import can
    from firmware_sim.plausibility import SensorPlausibility
    from rig import registry
    from rig.bus.embedded.client import EmbeddedBus
    from rig.metrics import RunningIndices
    from rig.nodes.controller import ControllerNode
    from rig.nodes.device import DeviceFirmware
    from rig.protocol import E2EReceiver, load_protocol
    law, scenario = registry.resolve(device, None, None)
    board, adapter = registry.device_class(device), type(registry.make_controller(device, law, scenario))
    out: list[tuple[object, str, str]] = [(board, "step", "plant")]
    out += [(board, n, "sensing") for n in ("apply", "sense", "limit_faults", "fail_safe")]
    out += [(SensorPlausibility, "check", "plausibility")]
    out += [(adapter, n, "law") for n in ("step", "monitor")]
    out += [(DeviceFirmware, n, "firmware") for n in ("tick", "on_message", "drain")]
    out += [(ControllerNode, n, "node") for n in ("on_message", "poll")]
    out += [(E2EReceiver, "check", "e2e"), (RunningIndices, "add", "indices")]
    out += [(can.Message, "__init__", "message")]
    out += [(EmbeddedBus, "send", "bus send"), (EmbeddedBus, "recv", "bus recv")]
    out += [(c, n, n) for c in load_protocol(device).codecs for n in ("encode", "decode")]
    return [(obj, name, part) for obj, name, part in out if name in vars(obj)]  # own attributes only


class Instrumented:
    """A pair built and run with the wrappers on (what it binds at construction is wrapped too)."""

    def __init__(self, device: str, channel: str) -> None:
        self.timer = common.PartTimer(PARTS)
        patches = _patches(device)
        self._plain = [(obj, name, vars(obj)[name]) for obj, name, _ in patches]
        self._wrapped = [(obj, name, self.timer.wrap(part, vars(obj)[name])) for obj, name, part in patches]
        with self:
            self.pair = Pair(device, channel)

    def __enter__(self) -> "Instrumented":
        for obj, name, f in self._wrapped:
            setattr(obj, name, f)
        return self

    def __exit__(self, *_exc: object) -> None:
        for obj, name, f in self._plain:
            setattr(obj, name, f)


def _run(pair: Pair, ticks: int, timer: common.PartTimer | None = None
         ) -> tuple[list[int], dict[str, list[float]]]:
    """Per-tick ns of ``ticks`` ticks, and with ``timer`` each part's ns in each tick."""
    clock, tick = time.perf_counter_ns, pair.tick
    out: list[int] = []
    parts: dict[str, list[float]] = {p: [] for p in PARTS}
    for _ in range(ticks):
        if timer is not None:
            before, raw, top = timer.exclusive(), sum(timer.ns.values()), timer.top
        t0 = clock()
        tick()
        dt = clock() - t0
        out.append(dt)
        if timer is not None:
            after = timer.exclusive()
            for p in PARTS:
                parts[p].append(after[p] - before[p])
            # the rest: the tick less the wrapped calls, less the wrappers the rest called
            parts["rest"][-1] = dt - (sum(timer.ns.values()) - raw) - (timer.top - top) * timer.overhead
    return out, parts


def measure(plain: Pair, inst: Instrumented, ticks: int) -> dict[str, float]:
    """us per tick: ``total`` (uninstrumented), each part (instrumented), medians over the ticks.

    Medians, not means: a tick this shared machine preempted is hundreds of us; the mean
    (``total mean``) says how often that happened.
    """
    untimed, _ = _run(plain, ticks)
    timer = inst.timer
    with inst:
        timer.calibrate()
        timed, parts = _run(inst.pair, ticks, timer)
    total = statistics.median(untimed) / 1e3
    # wrappers slow what they wrap: each part's median, as its share of the instrumented tick, of the plain one
    scale = total / (statistics.median(timed) / 1e3)
    row = {p: statistics.median(parts[p]) / 1e3 * scale for p in PARTS}
    row["total"] = total
    row["total mean"] = sum(untimed) / ticks / 1e3
    row["instrumented"] = statistics.median(timed) / 1e3
    return row


def run_rounds(devices: Sequence[str], ticks: int, rounds: int, label: str = "") -> dict[str, list[dict]]:
    """Every round's row per device (each with its ``baseline``), printed as it comes."""
    pairs = {d: Pair(d, f"tick{os.getpid()}{d[:3]}") for d in devices}
    inst = {d: Instrumented(d, f"tick{os.getpid()}{d[:3]}i") for d in devices}
    try:
        for d in devices:
            _run(pairs[d], 300)  # boot, NMT start, enable; caches warm
            with inst[d]:
                _run(inst[d].pair, 300)
            for p in (pairs[d], inst[d].pair):
                if not p.fw.enabled:
                    raise RuntimeError(f"{p.device}: the board is not enabled after 300 ticks")
        rows: dict[str, list[dict]] = {d: [] for d in devices}
        for rnd in range(rounds):
            k = rnd % len(devices)
            for dev in list(devices[k:]) + list(devices[:k]):
                base = baseline_us()
                row = measure(pairs[dev], inst[dev], ticks)
                row["baseline"] = base
                rows[dev].append(row)
                print(f"{label}round {rnd} {dev:14s} baseline {base:6.1f} us  total {row['total']:6.1f} us "
                      f"(mean {row['total mean']:6.1f}, instrumented {row['instrumented']:6.1f}); "
                      + " ".join(f"{p} {row[p]:.2f}" for p in PARTS), flush=True)
        for p in [*pairs.values(), *(i.pair for i in inst.values())]:
            if not p.fw.enabled or p.fw.fail_safe:
                raise RuntimeError(f"{p.device}: the board left the enabled state: {p.fw.events[-3:]}")
        return rows
    finally:
        for p in [*pairs.values(), *(i.pair for i in inst.values())]:
            p.close()


def summary(rows: dict[str, list[dict]]) -> dict[str, dict[str, float]]:
    """Per device: the median over rounds of each figure (us) and of each round's ratio to its baseline."""
    out = {}
    for dev, rs in rows.items():
        med = {k: statistics.median(r[k] for r in rs) for k in rs[0]}
        for k in (*PARTS, "total"):
            med[k + " ratio"] = statistics.median(r[k] / r["baseline"] for r in rs)
        out[dev] = med
    return out


def print_table(summ: dict[str, dict[str, float]]) -> None:
    devs = list(summ)
    print("part (us per tick, medians; x = ratio to the round's baseline)".ljust(40)
          + "".join(f"{d:>24s}" for d in devs))
    for k in ("baseline", *PARTS, "total", "total mean"):
        cells = []
        for d in devs:
            s = summ[d]
            cells.append(f"{s[k]:8.2f} us" + (f" x{s[k + ' ratio']:7.3f}" if k + " ratio" in s else " " * 9))
        print(f"  {k:38s}" + "".join(f"{c:>24s}" for c in cells))


def _child(tree: Path, args: argparse.Namespace) -> dict[str, list[dict]]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--rounds", "1",
           "--ticks", str(args.ticks), "--devices", ",".join(args.devices), "--json"]
    env = dict(os.environ, PYTHONPATH=str(tree), **{common.CODE_ENV: str(tree)})
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
    lines = proc.stdout.splitlines()
    for line in lines[:-1]:
        print(f"  [{tree.name}] {line}")
    return json.loads(lines[-1])


def compare(args: argparse.Namespace) -> None:
    """This tree and ``args.compare`` alternating, one fresh process per round and tree."""
    trees = [ROOT, Path(args.compare).resolve()]
    rows: dict[Path, dict[str, list[dict]]] = {t: {d: [] for d in args.devices} for t in trees}
    for rnd in range(args.rounds):
        for tree in (trees if rnd % 2 == 0 else trees[::-1]):
            for dev, rs in _child(tree, args).items():
                rows[tree][dev].extend(rs)
    summ = {t: summary(rows[t]) for t in trees}
    for t in trees:
        print(f"{t}:")
        print_table(summ[t])
    print(f"this tree / {trees[1].name}, medians of per-round ratios to the baseline:")
    for dev in args.devices:
        new, old = summ[ROOT][dev], summ[trees[1]][dev]
        print(f"  {dev:14s} " + " ".join(
            f"{k} {old[k + ' ratio']:.3f}->{new[k + ' ratio']:.3f}" for k in (*PARTS, "total")))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=None, help="ticks per measurement (default 3000)")
    ap.add_argument("--rounds", type=int, default=None, help="rounds, device order rotated (default 5)")
    ap.add_argument("--devices", type=lambda s: s.split(","), default=list(DEVICES))
    ap.add_argument("--short", action="store_true", help="the quick mode: 300 ticks, 2 rounds")
    ap.add_argument("--compare", metavar="TREE", help="another checkout, run alternating with this one")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    quick = (300, 2) if args.short else (3000, 5)
    args.ticks = quick[0] if args.ticks is None else args.ticks
    args.rounds = quick[1] if args.rounds is None else args.rounds
    if args.compare:
        compare(args)
        return 0
    code = Path(rig.__file__).resolve().parents[1]  # the checkout whose code runs (common.CODE_ENV)
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} CPUs; "
          f"{args.ticks} ticks x {args.rounds} rounds per device; code from {code}", flush=True)
    rows = run_rounds(args.devices, args.ticks, args.rounds)
    if args.json:
        print(json.dumps(rows))
        return 0
    print_table(summary(rows))
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
