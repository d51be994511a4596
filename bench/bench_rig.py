"""Benchmark of the whole rig at 1 kHz beside a ping-pong floor and a naive loop, interleaved.

    python bench/bench_rig.py [--seconds 60] [--rounds 3] [--devices ...] [--timing both] [--short] [--three]

Per timing (embedded bus ``ideal``, then ``bitrate`` at 1 Mbit/s), each round
runs, in an order rotated per round, each contestant for ``--seconds/--rounds``:

- ``floor``: two processes over a Unix socket pair (``multiprocessing.Pipe``):
  a :class:`rig.realtime.clock.TickClock` ticker sends a record each tick, an echo sends
  it back; no bus, no codec, no law;
- ``naive``: two processes over the embedded bus, cantools' generic
  ``encode_message``/``decode_message`` per frame (the hydraulic DBC), the
  "device" paced by ``time.sleep(0.001)``, the "controller" a P law;
- ``rig DEVICE``: ``rig run DEVICE`` itself (bus server, recorder, device,
  controller as processes), its figures read from ``rig run --report``;
- ``rig DEVICE (python)`` (with ``--python-path``): the same with the embedded
  bus's per-frame path in Python (``HILRIG_PURE_PYTHON=1``), interleaved;
- ``rig DEVICE sync`` (with ``--cycle sync`` or ``both``): ``rig run --cycle sync``, the
  SYNC producer node (``rig sync``) sending SYNC at 1 kHz and the board sampling on each
  (``--cycle sync`` alone drops the device-clocked rows);
- ``rig DEVICE +SDO`` (with ``--sdo other`` or ``both``): the device-clocked run with a
  python-canopen master (a process of its own on the run's channel, SCHED_OTHER as a tool a
  user starts) uploading 0x1001 and 0x1018 from the board's SDO server, a pair every 10 ms;
  beside the ``rig DEVICE`` row, its tick work; ``rig DEVICE +SDO fifo`` (``--sdo fifo`` or
  ``both``): the same master at SCHED_FIFO 50, below the loops (the bus's send lock is one
  lock for every sender: a preempted SCHED_OTHER sender holding it delays the board's send);
  ``rig DEVICE +SDO noceil`` (``--sdo ceiling``, with ``+SDO``): the SCHED_OTHER master with the
  lock's priority ceiling off (``HILRIG_LOCK_CEILING=0``, rig.bus.embedded.ceiling), so that the
  two rows show what the ceiling does;
- ``three boards`` (with ``--three``): ``rig run hydraulic gyro electrostatic``, the three
  boards on one bus (one bus server and recorder, a device and a controller per board); per
  board its misses per 1e5 ticks and their ratio to the round's floor, the recorder's loss,
  the CPU of every process and in all (the conductor's own measure, ``rig run --report``);
- ``rig DEVICE +QoS`` (with ``--cpu-latency US``): the same with ``rig run
  --cpu-latency US``, device and controller holding that CPU wake-up latency
  target (PM QoS; 0 us is what cyclictest holds), interleaved with the rest.

Figures: deadline misses per 1e5 ticks (a tick whose previous sensor frame got
no command; behind its clock the floor's ticker and the rig's board catch up paced,
each tick once the one before is answered or a period on), round trip p50/p99 (rig and naive: sensor end of frame to command
end of frame on the bus; floor: send to echo received), tick lateness p99
(naive: each interval's excess over 1 ms), CPU of each process (% of one core,
steady state), recorder loss (frames on the bus minus recorded). Medians of
the rounds; goals checked on the ``ideal`` medians.  With both cycles, the paper's tracking
indices of each SYNC run over its round's device-clocked run (goal: the median ratio within
10 %); with ``--sdo``, the board's tick work p50/p99 with SDO traffic over without (goal: p99
not 10 % higher).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import select
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common as bc  # noqa: E402
from rig.bus.embedded import wire  # noqa: E402
from rig.realtime.clock import TickClock  # noqa: E402
from rig.metrics import StatsRing, percentiles_us  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEVICES = ("hydraulic", "gyro", "electrostatic")
BITRATE = 1_000_000
QOS = " +QoS"  # the suffix of a rig contestant run with --cpu-latency
PY = " (python)"  # ... and of one run with the bus's per-frame path in Python
SYNC = " sync"  # ... and of one run in the SYNC cycle (rig run --cycle sync)
SDO = " +SDO"  # ... and of one with a canopen master uploading from the board's SDO server
FIFO = " fifo"  # ... that master at SCHED_FIFO (after SDO: " +SDO fifo")
NOCEIL = " noceil"  # ... that master SCHED_OTHER without the bus lock's ceiling (" +SDO noceil")
RELAY = " relay"  # ... and of one whose bus server relays every frame (rig bus serve --relay)
SDO_MASTER_PRIORITY = 50  # below the device (60) and the controller (59)
SDO_PERIOD_S = 0.01  # one upload of 0x1001 and one of 0x1018 per period
SDO_MARGIN_S = 0.2  # the master's uploads end this long before the run's control time
INDEX_GOAL = 0.10  # the SYNC run's tracking indices within 10 % of the device-clocked run's
WORK_GOAL = 1.10  # the tick work p99 with SDO traffic at most 10 % over without
SETTLE_S = 2.0  # CPU is counted from this long after a process appears (imports, start-up)
THREE = "three boards"  # the contestant of rig run hydraulic gyro electrostatic (--three)
# the default mode's goals (bitrate timing at 1 Mbit/s): one board's misses over the floor's,
# its round trip over the floor's plus both frames' wire time, the rig's CPU; per board of three
BITRATE_MISSES, BITRATE_RTT_US, BITRATE_CPU, THREE_MISSES = 1.25, 100.0, 35.0, 2.0


def _rt(priority: int, realtime: bool) -> None:
    if realtime:
        from rig.realtime.sched import apply_realtime
        apply_realtime(priority=priority)  # the device's and controller's priorities in rig run


def _figures(misses: int, ticks: int, rtt_ns: StatsRing | np.ndarray, late_us: np.ndarray,
             cpu: dict[str, float]) -> dict[str, float]:
    rtt = rtt_ns.values_us() if isinstance(rtt_ns, StatsRing) else np.asarray(rtt_ns) / 1e3
    r50, r99 = percentiles_us(rtt, (50, 99))
    row = {"misses_1e5": misses / max(ticks, 1) * 1e5, "rtt_p50": r50, "rtt_p99": r99,
           "late_p99": percentiles_us(np.asarray(late_us), (99,))[0], "ticks": float(ticks)}
    row.update({f"cpu {k}": v for k, v in cpu.items()})
    return row


# -- the floor: a ticker and an echo over a socket pair ----------------------------------
def _floor_echo(conn, realtime: bool) -> None:
    _rt(59, realtime)
    conn.send_bytes(b"ready")
    t0, c0 = time.perf_counter(), time.process_time()
    while (data := conn.recv_bytes()) != b"stop":
        conn.send_bytes(data)
    cpu = 100 * (time.process_time() - c0) / (time.perf_counter() - t0)
    conn.send_bytes(b"cpu %f" % cpu)


def _floor_ticker(conn, n: int, realtime: bool, out) -> None:
    _rt(60, realtime)
    clock, rtt = TickClock(1_000_000), StatsRing()
    misses, awaiting, sent = 0, False, 0

    def answer() -> None:
        nonlocal awaiting
        conn.recv_bytes()
        if awaiting:
            rtt.add(time.perf_counter_ns() - sent)
            awaiting = False
    conn.recv_bytes()  # the echo is up: start ticking (rig run's device too waits for its NMT start)
    t0, c0 = time.perf_counter(), time.process_time()
    clock.start()
    while clock.k < n:
        wait = clock.remaining_s()
        if wait > 0:
            # select(2), not conn.poll(): poll(2) rounds the timeout up to whole milliseconds
            if select.select([conn], [], [], wait)[0]:
                answer()
            continue
        clock.begin_tick()
        misses += awaiting
        sent = time.perf_counter_ns()
        conn.send_bytes(b"tick%07d" % clock.k)
        awaiting = True
        clock.end_tick()
        if clock.remaining_s() <= 0 and select.select([conn], [], [], clock.period_ns / 1e9)[0]:
            answer()  # catching up: the next tick once this one is answered or a period on, as
            # the rig's board and SYNC producer (rig.realtime.loops.await_answer)
    cpu = 100 * (time.process_time() - c0) / (time.perf_counter() - t0)
    out.put(_figures(misses, n, rtt, clock.lateness.values_us(), {"ticker": cpu}))


def run_floor(ctx, n: int, realtime: bool, _timing: str) -> dict[str, float]:
    a, b = ctx.Pipe(duplex=True)  # a Unix socket pair
    out = ctx.Queue()
    echo = ctx.Process(target=_floor_echo, args=(b, realtime))
    ticker = ctx.Process(target=_floor_ticker, args=(a, n, realtime, out))
    echo.start()
    ticker.start()
    row = out.get(timeout=n / 1000 * 3 + 60)
    ticker.join(10)
    a.send_bytes(b"stop")
    while not (reply := a.recv_bytes()).startswith(b"cpu "):
        pass  # the last tick's echo, unread by the ticker
    row["cpu echo"] = float(reply[4:])
    echo.join(10)
    a.close()
    return row


# -- the naive loop: python-can, cantools' generic codec, time.sleep -------------------------
def _naive_db():
    import cantools
    from rig.protocol import dbc_path
    db = cantools.database.load_file(str(dbc_path("hydraulic")))
    return db, db.get_message_by_name("HYD_Sensors"), db.get_message_by_name("HYD_Command")


def _naive_controller(channel: str, timing: str, realtime: bool, ready, out) -> None:
    from rig.bus.embedded.client import EmbeddedBus
    import can
    db, sensors, command = _naive_db()
    bus = EmbeddedBus(channel, timing=timing, linger=0.3)
    _rt(59, realtime)
    ready.set()
    t0, c0, k = time.perf_counter(), time.process_time(), 0
    while True:
        msg = bus.recv(timeout=2.0)
        if msg is None or msg.arbitration_id == 0x7FF:
            break
        values = db.decode_message(msg.arbitration_id, msg.data)
        u = max(-1.0, min(1.0, 20.0 * (0.05 - values["Position"])))  # a P law on the position
        data = db.encode_message(command.frame_id, {"CRC": 0, "Counter": k % 15, "Enable": 1,
                                                    "ResetFault": 0, "SpoolCmd": u})
        bus.send(can.Message(arbitration_id=command.frame_id, data=data, is_extended_id=False))
        k += 1
    out.put({"cpu controller": 100 * (time.process_time() - c0) / (time.perf_counter() - t0)})
    bus.shutdown()


def _naive_device(channel: str, timing: str, n: int, realtime: bool, ready, out) -> None:
    from rig.bus.embedded.client import EmbeddedBus
    import can
    db, sensors, command = _naive_db()
    bus = EmbeddedBus(channel, timing=timing, linger=0.3, receive_own_messages=True,
                      can_filters=[{"can_id": sensors.frame_id, "can_mask": 0x7FF},
                                   {"can_id": command.frame_id, "can_mask": 0x7FF}])
    _rt(60, realtime)
    ready.wait(30)
    late, rtt = np.zeros(n), StatsRing()
    pos, misses, awaiting, sensor_ts = 0.05, 0, False, None
    t0, c0 = time.perf_counter(), time.process_time()
    prev = time.perf_counter_ns()
    for k in range(n):
        time.sleep(0.001)
        now = time.perf_counter_ns()
        late[k], prev = (now - prev - 1_000_000) / 1e3, now
        got = False
        while (msg := bus.recv(timeout=0)) is not None:
            if msg.arbitration_id == sensors.frame_id:
                sensor_ts = msg.timestamp  # our own frame back, with its bus time
            else:
                u = db.decode_message(msg.arbitration_id, msg.data)["SpoolCmd"]
                pos = min(0.1, max(0.0, pos + 1e-4 * u))
                if awaiting and sensor_ts is not None:
                    rtt.add(int((msg.timestamp - sensor_ts) * 1e9))
                got, awaiting = True, False
        misses += awaiting and not got
        data = db.encode_message(sensors.frame_id, {"CRC": 0, "Counter": k % 15, "Position": pos,
                                                    "P1": 2e6, "P2": 1e6})
        bus.send(can.Message(arbitration_id=sensors.frame_id, data=data, is_extended_id=False))
        awaiting = True
    cpu = 100 * (time.process_time() - c0) / (time.perf_counter() - t0)
    bus.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
    out.put(_figures(misses, n, rtt, late, {"device": cpu}))
    bus.shutdown()


def run_naive(ctx, n: int, realtime: bool, timing: str) -> dict[str, float]:
    channel = f"naive{os.getpid()}-{time.monotonic_ns() % 10**9}"
    ready, out = ctx.Event(), ctx.Queue()
    ctl = ctx.Process(target=_naive_controller, args=(channel, timing, realtime, ready, out))
    dev = ctx.Process(target=_naive_device, args=(channel, timing, n, realtime, ready, out))
    ctl.start()
    dev.start()
    row: dict[str, float] = {}
    for _ in range(2):
        row.update(out.get(timeout=n / 1000 * 3 + 60))
    dev.join(10)
    ctl.join(10)
    return row


# -- a canopen master beside the rig: SDO uploads from the board's server -----------------------
def _sdo_master(channel: str, device: str, fifo: bool, stop, out, ceiling_off: bool = False,
                seconds: float = float("inf")) -> None:
    """Upload 0x1001 and 0x1018.1-4 (in turn) every ``SDO_PERIOD_S`` from the board's first
    heartbeat for ``seconds`` (the run's control time), or until ``stop`` or the bus ends.

    Not into the run's shutdown: a request sent after the bus server's last count but before the
    recorder's would be a frame recorded and never counted on the bus."""
    if ceiling_off:  # before the bus is opened: its ports read it then
        from rig.bus.embedded.ceiling import CEILING_ENV
        os.environ[CEILING_ENV] = "0"
    import logging
    import canopen
    from rig.nodes import od as board_od
    from rig.bus.embedded.wire import channel_in_use
    from rig.protocol import DEFAULT_NODE_IDS
    # the bus ending under the notifier's thread is this process's expected end, not an error
    logging.disable(logging.CRITICAL)
    threading.excepthook = lambda _args: None
    node_id = DEFAULT_NODE_IDS[device]
    deadline = time.monotonic() + 60
    while not channel_in_use(channel):  # rig run starts the channel's server: join, never start one
        if stop.wait(0.02) or time.monotonic() > deadline:
            out.put({"sdo uploads": 0.0, "sdo errors": 0.0})
            return
    if fifo:  # before the notifier's thread starts: it inherits the policy
        _rt(SDO_MASTER_PRIORITY, True)
    network = canopen.Network()
    # only the SDO replies and the heartbeat reach the master's notifier
    network.connect(interface="hilrig", channel=channel, start_server=False,
                    can_filters=[{"can_id": 0x580 + node_id, "can_mask": 0x7FF},
                                 {"can_id": 0x700 + node_id, "can_mask": 0x7FF}])
    node = network.add_node(node_id, str(board_od.eds_path(device)))
    uploads = errors = 0
    latency = StatsRing()
    t0 = c0 = 0.0
    try:
        node.nmt.wait_for_heartbeat(timeout=30)  # the board is up
        t0, c0 = time.perf_counter(), time.process_time()
        k, due = 0, time.perf_counter()
        end = due + seconds - SDO_MARGIN_S
        while not stop.is_set() and time.perf_counter() < end:
            for index, sub in ((0x1001, 0), (0x1018, 1 + k % 4)):
                s0 = time.perf_counter_ns()
                try:
                    node.sdo.upload(index, sub)
                    uploads += 1
                    latency.add(time.perf_counter_ns() - s0)
                except canopen.SdoError:
                    errors += 1
            k += 1
            due += SDO_PERIOD_S
            stop.wait(max(0.0, due - time.perf_counter()))
    except Exception:  # noqa: BLE001 - the run ended and its bus with it
        pass
    finally:
        wall = time.perf_counter() - t0 if t0 else 0.0
        row = {"sdo uploads": float(uploads), "sdo errors": float(errors),
               "sdo rate": uploads / wall if wall > 0 else float("nan"),
               "cpu sdo master": 100 * (time.process_time() - c0) / wall if wall > 0 else float("nan")}
        if uploads:
            row["sdo_p50"], row["sdo_p99"] = percentiles_us(latency.values_us(), (50, 99))
        out.put(row)
        try:
            network.disconnect()
        except Exception:  # noqa: BLE001 - the bus is gone already
            pass


# -- the rig itself: rig run, its CPU sampled from /proc ----------------------------------------
_ROLES = {"bus": "bus server", "record": "recorder", "device": "device", "control": "controller",
          "sync": "sync producer"}


def _role(cmdline: list[str]) -> str:
    if "rig.cli.main" in cmdline:
        i = cmdline.index("rig.cli.main")
        return _ROLES.get(cmdline[i + 1] if i + 1 < len(cmdline) else "", "conductor")
    return "other"


class CpuSampler(threading.Thread):
    """Samples the CPU time of a process tree every 0.25 s (sleeping between samples)."""

    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        self.pid = pid
        self.first: dict[int, tuple[str, float, float]] = {}
        self.last: dict[int, tuple[float, float]] = {}
        self.seen: dict[int, float] = {}
        self.done = threading.Event()

    def run(self) -> None:
        import psutil
        while not self.done.wait(0.25):
            try:
                root = psutil.Process(self.pid)
                procs = [root, *root.children(recursive=True)]
            except psutil.Error:
                continue
            now = time.monotonic()
            for p in procs:
                cpu = bc.cpu_seconds(p.pid)
                if cpu is None:
                    continue
                self.seen.setdefault(p.pid, now)
                if p.pid not in self.first and now - self.seen[p.pid] >= SETTLE_S:
                    try:
                        self.first[p.pid] = (_role(p.cmdline()), now, cpu)
                    except psutil.Error:
                        continue
                if p.pid in self.first:
                    self.last[p.pid] = (now, cpu)

    def percent(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for pid, (role, t0, c0) in self.first.items():
            t1, c1 = self.last[pid]
            if t1 - t0 > 0.5:
                out[role] = out.get(role, 0.0) + 100 * (c1 - c0) / (t1 - t0)
        return out


def _rig_contestant(name: str) -> tuple[str, bool, bool, str, str | None]:
    """``rig DEVICE[ +QoS| (python)| sync| +SDO| +SDO fifo| +SDO noceil]`` -> (DEVICE, CPU latency
    target, Python path, cycle, SDO master's scheduling: None (no master), "other", "fifo" or
    "noceil" (SCHED_OTHER, the lock's ceiling off))."""
    device = name[4:]
    sdo = ("fifo" if device.endswith(SDO + FIFO) else "noceil" if device.endswith(SDO + NOCEIL)
           else "other" if device.endswith(SDO) else None)
    return (device.removesuffix(QOS).removesuffix(PY).removesuffix(SYNC).removesuffix(FIFO)
            .removesuffix(NOCEIL)
            .removesuffix(SDO).removesuffix(RELAY), device.endswith(QOS), device.endswith(PY),
            "sync" if device.endswith(SYNC) else "device", sdo)


def run_rig(device: str, seconds: float, realtime: bool, timing: str, tmp: Path,
            cpu_latency_us: int | None = None, pure: bool = False, cycle: str = "device",
            sdo: str | None = None, relay: bool = False) -> dict[str, float]:
    report = tmp / f"rig-{device}-{time.monotonic_ns()}.json"
    channel = f"bench{os.getpid()}-{time.monotonic_ns() % 10**9}"
    argv = [sys.executable, "-m", "rig.cli.main", "run", device, "--duration", f"{seconds:g}",
            "--cycle", cycle, "--channel", channel,
            "--out", str(tmp / "logs"), "--report", str(report), "--bus-timing", timing,
            "--bitrate", str(BITRATE), "--realtime", "auto" if realtime else "off"]
    if cycle == "sync":  # the SYNC from a producer node of its own, as the SYNC rows measure
        argv += ["--sync-producer", "node"]
    if cpu_latency_us is not None:
        argv += ["--cpu-latency", str(cpu_latency_us)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    if pure:
        env[wire.PURE_ENV] = "1"
    if relay:
        env["HILRIG_BUS_RELAY"] = "1"
    master = None
    if sdo is not None:
        ctx = mp.get_context("spawn")
        stop, out = ctx.Event(), ctx.Queue()
        master = ctx.Process(target=_sdo_master, args=(channel, device, sdo == "fifo" and realtime,
                                                       stop, out, sdo == "noceil", seconds))
        master.start()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, cwd=REPO)
    sampler = CpuSampler(proc.pid)
    sampler.start()
    try:
        text, _ = proc.communicate(timeout=seconds + 90)
    finally:
        sampler.done.set()
        sampler.join(2)
        traffic: dict[str, float] = {}
        if master is not None:
            stop.set()
            traffic = out.get(timeout=60)
            master.join(10)
    if not report.exists():
        raise RuntimeError(f"rig run {device} wrote no report (exit {proc.returncode}):\n{text.decode()[-2000:]}")
    r = json.loads(report.read_text())
    dev, ctl, rec = (r["reports"].get(k, {}) for k in ("device", "controller", "recorder"))
    rt = next((row for row in rec.get("timing", ()) if row.get("device") == device
               and row.get("scope", "run") == "run"), {})
    ticks = int(ctl.get("counters", {}).get("sensor_ok", 0))
    row = {"misses_1e5": dev["counters"]["deadline_misses"] / max(ticks, 1) * 1e5,
           "rtt_p50": rt.get("round_trip_p50_us", float("nan")),
           "rtt_p99": rt.get("round_trip_p99_us", float("nan")),
           "late_p99": dev["timing"]["late_p99_us"], "ticks": float(ticks)}
    sync = dev.get("sync") or {}
    if cycle == "sync":  # the board's cycle work is the SYNC's; the 1 ms clock only keeps time
        row.update(work_p99=sync.get("work_p99_us", float("nan")),
                   sync_dev_p50=sync.get("deviation_p50_us", float("nan")),
                   sync_dev_p99=sync.get("deviation_p99_us", float("nan")))
    else:
        row["work_p99"] = dev["timing"]["work_p99_us"]
        row["work_p50"] = dev["timing"]["work_p50_us"]
    producer = r["reports"].get("sync") or {}
    if producer:  # rig sync's own figures: its lateness and the periods it had to skip
        row.update(producer_late_p99=producer["timing"]["late_p99_us"],
                   producer_late_max=producer["timing"]["late_max_us"],
                   producer_late_syncs=float(producer.get("late_syncs", 0)),
                   producer_missed=float(producer["missed_periods"]))
    row["watchdog_trips"] = float(dev["counters"]["watchdog_trips"])
    row["fail_safe"] = float(bool((dev.get("final_state") or {}).get("FailSafe")))
    row.update({f"index {k}": v for k, v in ctl.get("indices", {}).items()})
    row.update(traffic)
    on_bus, recorded = (r.get("bus_stats") or {}).get("frames"), rec.get("frames_written")
    row["recorder_loss"] = float(on_bus - recorded) if on_bus is not None and recorded is not None \
        else float("nan")
    row.update({f"cpu {k}": v for k, v in sampler.percent().items()})
    if r.get("problems"):
        print(f"  rig run {device}: problems: {'; '.join(p.splitlines()[0] for p in r['problems'])}")
    return row


def run_three(seconds: float, realtime: bool, timing: str, tmp: Path) -> dict[str, float]:
    """``rig run hydraulic gyro electrostatic``: per board misses and round trip, the worst of
    them in the table's columns, the recorder's loss, each process's CPU (the conductor's)."""
    report = tmp / f"rig-three-{time.monotonic_ns()}.json"
    channel = f"bench{os.getpid()}-{time.monotonic_ns() % 10**9}"
    argv = [sys.executable, "-m", "rig.cli.main", "run", *DEVICES, "--duration", f"{seconds:g}",
            "--channel", channel, "--out", str(tmp / "logs"), "--report", str(report),
            "--bus-timing", timing, "--bitrate", str(BITRATE), "--realtime", "auto" if realtime else "off"]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    proc = subprocess.run(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, cwd=REPO,
                          timeout=seconds + 120)
    if not report.exists():
        raise RuntimeError(f"rig run (three boards) wrote no report (exit {proc.returncode}):\n"
                           f"{proc.stdout.decode()[-2000:]}")
    r = json.loads(report.read_text())
    row: dict[str, float] = {}
    for device in DEVICES:
        dev = r["reports"][f"device {device}"]
        ctl = r["reports"][f"controller {device}"]
        ticks = int(ctl.get("counters", {}).get("sensor_ok", 0))  # as the single-board rows count
        rtt = r["boards"][device]["round_trip_us"]
        row.update({f"misses_1e5 {device}": dev["counters"]["deadline_misses"] / max(ticks, 1) * 1e5,
                    f"rtt_p50 {device}": rtt["p50"] or float("nan"),
                    f"rtt_p99 {device}": rtt["p99"] or float("nan"),
                    f"late_p99 {device}": dev["timing"]["late_p99_us"],
                    f"watchdog_trips {device}": float(dev["counters"]["watchdog_trips"])})
    for key in ("misses_1e5", "rtt_p50", "rtt_p99", "late_p99"):
        row[key] = max(row[f"{key} {d}"] for d in DEVICES)
    on_bus, recorded = (r.get("bus_stats") or {}).get("frames"), r["reports"].get("recorder", {}).get("frames_written")
    row["frames_on_bus"] = float("nan") if on_bus is None else float(on_bus)
    row["frames_recorded"] = float("nan") if recorded is None else float(recorded)
    row["recorder_loss"] = row["frames_on_bus"] - row["frames_recorded"]
    row["rx_overruns"] = float(((r.get("bus_stats") or {}).get("errors") or {}).get("rx_overruns", float("nan")))
    row.update({f"cpu {k}": v for k, v in (r.get("cpu_percent") or {}).items()})
    if r.get("problems"):
        print(f"  rig run (three boards): problems: {'; '.join(p.splitlines()[0] for p in r['problems'])}")
    return row


def three_boards(results: dict[str, list[dict[str, float]]]) -> bool:
    """Per round: each board's misses/1e5 and their ratio to the round's floor, recorder loss and
    overruns, CPU in all and per process; whether no round lost a frame."""
    rows, floor = results.get(THREE), results.get("floor")
    if not rows or not floor:
        return True
    print(f"  {THREE} on one bus, per round (ratio: misses/1e5 over the round's floor's):")
    for i, (row, f) in enumerate(zip(rows, floor), 1):
        boards = ", ".join(
            f"{d} {row[f'misses_1e5 {d}']:.0f}"
            + _ratio_text(_over_floor(row[f'misses_1e5 {d}'], f['misses_1e5']))
            + f" rtt p99 {row[f'rtt_p99 {d}']:.0f} us" for d in DEVICES)
        cpu = {k[4:]: v for k, v in row.items() if k.startswith("cpu ")}
        print(f"    round {i}: floor {f['misses_1e5']:.0f}; {boards}")
        print(f"      frames on the bus {row['frames_on_bus']:.0f}, recorded {row['frames_recorded']:.0f} "
              f"(loss {row['recorder_loss']:.0f}), rx overruns {row['rx_overruns']:.0f}; CPU total "
              f"{sum(cpu.values()):.1f} % of one core: " + ", ".join(f"{k} {v:.1f}" for k, v in cpu.items()))
    met = all(r["recorder_loss"] == 0 for r in rows)
    print(f"  goal {THREE}: no recorder loss in any round {'met' if met else 'NOT met'}")
    return met


def rig_cpu(m: dict[str, float]) -> float:
    """The rig's CPU, % of one core: every process of the run but the conductor."""
    return sum(v for k, v in m.items() if k.startswith("cpu ") and k[4:] not in ("conductor", "other"))


def bitrate_goals(name: str, m: dict[str, float], floor: dict[str, float]) -> dict[str, bool]:
    """The default mode's goals of one board's medians ``m`` against the floor's."""
    sensor, command = wire_us(_rig_contestant(name)[0])
    return {f"misses <= {BITRATE_MISSES:g}x floor": m["misses_1e5"] <= BITRATE_MISSES * floor["misses_1e5"],
            f"rtt p99 <= floor + wire {sensor + command:.0f} + {BITRATE_RTT_US:.0f} us":
                m["rtt_p99"] <= floor["rtt_p99"] + sensor + command + BITRATE_RTT_US,
            f"CPU <= {BITRATE_CPU:.0f} % of a core": rig_cpu(m) <= BITRATE_CPU}


def three_goals(rows: list[dict[str, float]], floor: list[dict[str, float]]) -> dict[str, bool]:
    """Three boards: each board's median over the rounds of its misses over the round's floor's
    (no miss on a floor of none is ratio 0: not worse than the floor; a miss on it, infinite)."""
    return {f"{d} misses <= {THREE_MISSES:g}x floor": statistics.median(
        [_over_floor(r[f"misses_1e5 {d}"], f["misses_1e5"]) for r, f in zip(rows, floor)])
        <= THREE_MISSES for d in DEVICES}


def _over_floor(misses: float, floor: float) -> float:
    return misses / floor if floor else (0.0 if misses == 0 else float("inf"))


def _ratio_text(ratio: float) -> str:
    return f" ({ratio:.1f}x)" if math.isfinite(ratio) else " (misses on a floor of 0)"


def wire_us(device: str) -> tuple[float, float]:
    """Modelled wire time (us at 1 Mbit/s, stuffing of zero payload) of the sensor and command frames."""
    import can
    from rig.bus.bitlen import message_bits
    from rig.protocol import load_protocol
    proto = load_protocol(device)
    return tuple(message_bits(can.Message(arbitration_id=c.frame_id, is_extended_id=False,
                                          data=bytes(c.length))).total / BITRATE * 1e6
                 for c in (proto.sensors, proto.command))


# -- report -------------------------------------------------------------------------------------
def _ratios(num: list[dict[str, float]], den: list[dict[str, float]], key: str) -> list[float]:
    return [a[key] / b[key] if b.get(key) and key in a else float("nan") for a, b in zip(num, den)]


def paired(results: dict[str, list[dict[str, float]]], check: bool) -> bool:
    """Per device, SYNC over device-clocked tracking indices and +SDO over plain tick work, per
    round (the rounds pair runs close in time) and their medians; whether the goals hold."""
    ok = True
    for name in results:
        if not name.startswith("rig ") or _rig_contestant(name)[1:] != (False, False, "device", None):
            continue
        base = results[name]
        if (sync := results.get(name + SYNC)) is not None:
            # every index any round reported (a round whose run had a problem may lack them)
            keys = sorted({k for r in base + sync for k in r if k.startswith("index ")})
            print(f"  tracking indices {name[4:]}: SYNC run / device-clocked run, per round "
                  f"(ticks device-clocked / SYNC: "
                  + ", ".join(f"{a['ticks']:.0f}/{b['ticks']:.0f}" for a, b in zip(base, sync)) + ")")
            worst = 0.0
            for key in keys:
                ratios = _ratios(sync, base, key)
                med = bc.median_ratio(sync, base, key)
                worst = max(worst, abs(med - 1))
                rounds = "; ".join(f"{a.get(key, float('nan')):.4g} / {b.get(key, float('nan')):.4g} = {r:.3f}"
                                   for a, b, r in zip(sync, base, ratios))
                print(f"    {key[6:]:<16} {rounds};  median {med:.3f}")
            # two more readings of the same runs: each cycle's own median over the rounds (no
            # pairing), and how far one cycle's runs scatter among themselves (what a 10 % gap
            # has to stand out from)
            own = {key: statistics.median(a) / statistics.median(b) for key in keys
                   if (a := [r[key] for r in sync if key in r]) and (b := [r[key] for r in base if r.get(key)])}
            spread = {key: max(v) / min(v) for key in keys
                      if (v := [r[key] for r in base if r.get(key)]) and min(v) > 0}
            if own:
                print("    each cycle's median over the rounds, SYNC / device-clocked: "
                      + ", ".join(f"{key[6:]} {v:.3f}" for key, v in own.items())
                      + f"; worst {max(abs(v - 1) for v in own.values()):.1%}")
            if spread:
                print("    the device-clocked runs' own spread (max / min over the rounds): "
                      + ", ".join(f"{key[6:]} x{v:.2f}" for key, v in spread.items()))
            print("    watchdog trips / fail-safe at the end, per round: device-clocked "
                  + ", ".join(f"{a.get('watchdog_trips', 0):.0f}/{a.get('fail_safe', 0):.0f}" for a in base)
                  + "; SYNC " + ", ".join(f"{b.get('watchdog_trips', 0):.0f}/{b.get('fail_safe', 0):.0f}"
                                          for b in sync))
            if any("producer_late_p99" in b for b in sync):
                print("    SYNC producer per round: lateness p99 / max, SYNCs sent a period late, "
                      "periods skipped: " + ", ".join(
                          f"{b.get('producer_late_p99', float('nan')):.0f} / "
                          f"{b.get('producer_late_max', float('nan')):.0f} us, "
                          f"{b.get('producer_late_syncs', float('nan')):.0f}, "
                          f"{b.get('producer_missed', float('nan')):.0f}" for b in sync))
            met = bool(keys) and worst <= INDEX_GOAL
            print(f"  goal {name[4:]}: SYNC tracking indices within {INDEX_GOAL:.0%} of the device-clocked "
                  f"run's (median ratio, every index) {'met' if met else 'NOT met'}"
                  f" (worst {worst:.1%})")
            ok &= met or not check
        for suffix in (SDO, SDO + NOCEIL, SDO + FIFO):
            if (sdo := results.get(name + suffix)) is None:
                continue
            policy = ("SCHED_FIFO" if suffix.endswith(FIFO) else
                      "SCHED_OTHER, lock ceiling off" if suffix.endswith(NOCEIL) else "SCHED_OTHER")
            print(f"  board tick work {name[4:]}: with SDO traffic (master {policy}) / without, per round")
            for key in ("work_p50", "work_p99", "late_p99"):
                ratios = _ratios(sdo, base, key)
                rounds = "; ".join(f"{a[key]:.0f} / {b[key]:.0f} us = {r:.3f}"
                                   for a, b, r in zip(sdo, base, ratios))
                print(f"    {key.replace('_', ' '):<10} {rounds};  "
                      f"median {bc.median_ratio(sdo, base, key):.3f}")
            print("    SDO traffic per round: " + "; ".join(
                f"{r.get('sdo uploads', 0):.0f} uploads ({r.get('sdo rate', float('nan')):.0f}/s), "
                f"{r.get('sdo errors', 0):.0f} errors, latency p50 {r.get('sdo_p50', float('nan')):.0f} us "
                f"p99 {r.get('sdo_p99', float('nan')):.0f} us" for r in sdo))
            print("    device CPU without / with: " + "; ".join(
                f"{b.get('cpu device', float('nan')):.1f} / {a.get('cpu device', float('nan')):.1f} %"
                for a, b in zip(sdo, base)))
            med = bc.median_ratio(sdo, base, "work_p99")
            met = med <= WORK_GOAL and all(r.get("sdo uploads", 0) > 0 for r in sdo)
            print(f"  goal {name[4:]}{suffix}: tick work p99 with SDO traffic at most "
                  f"{WORK_GOAL - 1:.0%} over without (median ratio {med:.3f}) {'met' if met else 'NOT met'}")
            ok &= met or not check
    return ok


def report(timing: str, results: dict[str, list[dict[str, float]]], check: bool) -> bool:
    """Print one timing's table; return whether the goals hold (checked for ``ideal`` only)."""
    med = {name: bc.medians(rows) for name, rows in results.items()}
    print(f"\nembedded bus timing '{timing}'"
          + (f" at {BITRATE // 1000} kbit/s" if timing == "bitrate" else "")
          + f": medians of {len(next(iter(results.values())))} interleaved rounds")
    head = ["contestant", "misses/1e5", "rtt p50 us", "rtt p99 us", "late p99 us", "rec loss"]
    rows = [[name, bc.fmt(m["misses_1e5"], 0), bc.fmt(m["rtt_p50"]), bc.fmt(m["rtt_p99"]),
             bc.fmt(m["late_p99"]), bc.fmt(m.get("recorder_loss", float("nan")), 0)]
            for name, m in med.items()]
    print(bc.table(head, rows, first_width=22))
    for name, m in med.items():
        cpu = {k[4:]: v for k, v in m.items() if k.startswith("cpu ")}
        total = sum(v for k, v in cpu.items() if k not in ("conductor", "other"))
        print(f"  CPU {name:<20} " + ", ".join(f"{k} {v:.1f} %" for k, v in sorted(cpu.items()))
              + (f"  (total {total:.1f} % of one core)" if len(cpu) > 1 else ""))
    for name, runs in results.items():  # every round's figures, not only the medians
        print(f"  rounds {name:<20} misses/1e5 " + " / ".join(bc.fmt(r["misses_1e5"], 0) for r in runs)
              + "; CPU " + " / ".join(f"{rig_cpu(r):.1f}" for r in runs) + " % of a core")
    for name, m in med.items():
        if "work_p99" in m:
            print(f"  board cycle work p99 {name:<24} {m['work_p99']:.0f} us"
                  + (f"; SYNC interval deviation p50 {m['sync_dev_p50']:.0f} us, p99 {m['sync_dev_p99']:.0f} us"
                     if "sync_dev_p99" in m else ""))
    if timing == "bitrate":
        for name in med:
            if name.startswith("rig "):
                s, c = wire_us(_rig_contestant(name)[0])
                print(f"  wire time {name[4:]}: sensor frame {s:.0f} us, command frame {c:.0f} us "
                      f"(the bus round trip includes the command's)")
    ok = paired(results, check)
    ok &= three_boards(results) or not check
    if timing == "bitrate":  # the default mode's own goals, printed; the run's verdict is ideal's
        for name, m in med.items():
            if name.startswith("rig ") and _rig_contestant(name)[1:] == (False, False, "device", None) \
                    and not name.endswith(RELAY):
                goals = bitrate_goals(name, m, med["floor"])
                print(f"  goals (bitrate) {name}: "
                      + ", ".join(f"{g} {'met' if v else 'NOT met'}" for g, v in goals.items()))
        if results.get(THREE) and results.get("floor"):
            goals = three_goals(results[THREE], results["floor"])
            print(f"  goals (bitrate) {THREE}: "
                  + ", ".join(f"{g} {'met' if v else 'NOT met'}" for g, v in goals.items())
                  + f"; CPU {rig_cpu(med[THREE]):.1f} % of a core")
    if not check:
        return True
    floor = med["floor"]
    for name, m in med.items():
        if not name.startswith("rig "):
            continue
        goals = {"misses <= 2x floor": m["misses_1e5"] <= 2 * floor["misses_1e5"],
                 "rtt p99 <= floor + 300 us": m["rtt_p99"] <= floor["rtt_p99"] + 300,
                 "no recorder loss": all(r.get("recorder_loss") == 0 for r in results[name])}
        ok &= all(goals.values())
        print(f"  goals {name}: " + ", ".join(f"{g} {'met' if v else 'NOT met'}" for g, v in goals.items()))
    return ok


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="seconds per contestant in all (default 60)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds (default 3)")
    ap.add_argument("--devices", nargs="+", choices=DEVICES, default=list(DEVICES))
    ap.add_argument("--timing", choices=("ideal", "bitrate", "both"), default="both")
    ap.add_argument("--realtime", choices=("auto", "off"), default="auto",
                    help="SCHED_FIFO etc. for every loop, as rig run does (default auto)")
    ap.add_argument("--short", action="store_true", help="10 s per contestant in 2 rounds")
    ap.add_argument("--cpu-latency", type=int, default=None, metavar="US",
                    help="also run each rig DEVICE with rig run --cpu-latency US (+QoS rows)")
    ap.add_argument("--cycle", choices=("device", "sync", "both"), default="device",
                    help="the rig rows' cycle: device-clocked (default), SYNC-driven ('sync' rows), "
                         "or both, interleaved")
    ap.add_argument("--python-path", action="store_true",
                    help="also run each rig DEVICE with the bus's per-frame path in Python "
                         "(HILRIG_PURE_PYTHON=1; '(python)' rows)")
    ap.add_argument("--three", action="store_true",
                    help=f"also run the three boards on one bus, rig run {' '.join(DEVICES)} "
                         f"('{THREE}' row), interleaved with the rest")
    ap.add_argument("--relay", action="store_true",
                    help="also run each rig DEVICE with its bus server relaying every frame "
                         "(rig bus serve --relay: the path before node-to-node delivery; 'relay' rows)")
    ap.add_argument("--sdo", choices=("other", "fifo", "both", "ceiling"), default=None,
                    help="also run each rig DEVICE device-clocked with a canopen master uploading "
                         "0x1001 and 0x1018 every 10 ms, the master SCHED_OTHER ('+SDO' rows), "
                         "SCHED_FIFO 50 ('+SDO fifo') or both; 'ceiling': SCHED_OTHER with and "
                         "without the bus lock's priority ceiling ('+SDO', '+SDO noceil'); adds the "
                         "device-clocked rows")
    args = ap.parse_args(argv)
    seconds, rounds = (10.0, 2) if args.short else (args.seconds, args.rounds)
    if seconds <= 0 or rounds < 1:
        ap.error("--seconds must be positive and --rounds at least 1")
    per = seconds / rounds
    n = max(200, int(per * 1000))
    realtime = args.realtime == "auto"
    tmp = Path(tempfile.mkdtemp(prefix="hilrig-bench-rig-"))
    os.environ["HILRIG_RUNTIME_DIR"] = str(tmp)  # private bus servers, inherited by every child
    ctx = mp.get_context("spawn")
    names = ["floor", "naive"] + [f"rig {d}" for d in args.devices if args.cycle != "sync"]
    if args.cycle != "device":
        names += [f"rig {d}{SYNC}" for d in args.devices]
    if args.cpu_latency is not None:
        names += [f"rig {d}{QOS}" for d in args.devices]
    if args.python_path:
        names += [f"rig {d}{PY}" for d in args.devices]
    if args.sdo:
        names += [f"rig {d}" for d in args.devices if f"rig {d}" not in names]
        names += [f"rig {d}{SDO}" for d in args.devices if args.sdo != "fifo"]
        names += [f"rig {d}{SDO}{FIFO}" for d in args.devices if args.sdo in ("fifo", "both")]
        names += [f"rig {d}{SDO}{NOCEIL}" for d in args.devices if args.sdo == "ceiling"]
    if args.relay:
        names += [f"rig {d}{RELAY}" for d in args.devices]
    if args.three:
        names.append(THREE)
    ok = True
    print(f"rig benchmark: 1 kHz, {rounds} rounds of {per:g} s per contestant; realtime {args.realtime}")
    for timing in (("ideal", "bitrate") if args.timing == "both" else (args.timing,)):
        print(f"[{timing}] start: {bc.load_text()}")
        results: dict[str, list[dict[str, float]]] = {name: [] for name in names}
        for r in range(rounds):
            for name in bc.rotated(names, r):
                steal0 = bc.steal_seconds()
                if name == THREE:
                    row = run_three(per, realtime, timing, tmp)
                elif name.startswith("rig "):
                    device, qos, pure, cycle, sdo = _rig_contestant(name)
                    row = run_rig(device, per, realtime, timing, tmp,
                                  args.cpu_latency if qos else None, pure, cycle, sdo,
                                  relay=name.endswith(RELAY))
                else:
                    row = (run_floor if name == "floor" else run_naive)(ctx, n, realtime, timing)
                row["steal_ms"] = (bc.steal_seconds() - steal0) * 1e3
                results[name].append(row)
        print(f"[{timing}] end: {bc.load_text()}")
        ok &= report(timing, results, check=timing == "ideal")
        steal = {name: bc.medians(rows)["steal_ms"] for name, rows in results.items()}
        print("  steal (CPU time the hypervisor took, ms per run): "
              + ", ".join(f"{k} {v:.0f}" for k, v in steal.items()))
    print(f"\ngoals (ideal timing): {'met' if ok else 'NOT all met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
