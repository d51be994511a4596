"""Benchmark of the embedded CAN bus, each figure beside its baseline from the same run.

    python bench/bench_bus.py [--short]

1. latency between two processes (one-way and round trip, p50/p99/max), the
   bus in ``ideal`` and ``bitrate`` timing beside a raw Unix-socket echo, and
   the CPU time per frame of all processes (both nodes and the server);
   ``bitrate`` goes node to node as ``ideal`` does, ``bitrate-relayed`` through
   the server (``--relay``);
   the runs alternate (raw, ideal, bitrate, raw, ...) so drifting noise hits all;
   ``ideal-python`` is the bus with its per-frame path in Python
   (``HILRIG_PURE_PYTHON=1``), beside the C path that pip builds; both build a
   new can.Message per frame, as the rig's nodes do; ``ideal-reused`` builds
   none in the timed path (the echo sends back the message it received, as the
   raw echo sends back its bytes): the transport alone;
2. sustained throughput, 1 sender and 3 receivers, no frame lost: ``ideal``
   beside a raw Unix-socket stream of the same records; ``bitrate`` (direct
   and relayed) at 1 Mbit/s beside the analytic frame rate of the frames sent;
3. in ``bitrate`` timing, delivery lateness against each frame's modelled
   end of frame (``msg.timestamp``), p50/p99/max.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import select
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import common  # noqa: E402,F401  (the checkout on sys.path; started as the rig's own processes)
import can  # noqa: E402

from rig.bus.bitlen import message_bits  # noqa: E402
from rig.bus.embedded import wire  # noqa: E402
from rig.bus.embedded.client import EmbeddedBus, stats  # noqa: E402

STAMP = struct.Struct("<d")  # send time
SEQ = struct.Struct("<I")  # sequence number
PING_GAP_S = 0.0005  # between pings: like a 1 kHz loop, not a hot spin
RAW_RECORD = 33  # the bus's header + 8 data bytes


def _msg(ident: int, payload: bytes) -> can.Message:
    return can.Message(arbitration_id=ident, is_extended_id=False, data=payload.ljust(8, b"\0"))


# -- latency -------------------------------------------------------------------
def _bus_echo(channel: str, timing: str, reuse: bool, ready, out) -> None:
    bus = EmbeddedBus(channel, timing=timing, linger=0.3)
    oneway = []
    ready.set()
    cpu0 = time.process_time()
    while True:
        m = bus.recv()
        now = time.monotonic()
        if m.arbitration_id == 0x7FF:
            break
        oneway.append(now - STAMP.unpack_from(m.data)[0])
        if reuse:  # back what it received, as the raw echo does with its bytes
            m.arbitration_id = 0x101
            bus.send(m)
        else:  # a new can.Message per frame, as the rig's nodes build theirs
            bus.send(_msg(0x101, bytes(m.data)))
    out.put((oneway, time.process_time() - cpu0))
    bus.shutdown()


def _cpu_of(pid: int) -> float:
    """CPU seconds (user + system) a process has used, from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def serve_relayed(channel: str) -> subprocess.Popen:
    """A bitrate server that relays every frame (``--relay``), once it answers."""
    proc = subprocess.Popen([sys.executable, "-m", "rig.bus.embedded.server", "--channel",
                             channel, "--auto", "--linger", "0.3", "--relay"],
                            env=dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1])))
    deadline = time.monotonic() + 30
    while True:
        try:
            stats(channel, timeout=1.0)
            return proc
        except Exception:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("the relaying server did not start") from None
            time.sleep(0.05)


def _raw_echo(path: str, ready, out) -> None:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.connect(path)
    ready.set()
    oneway = []
    while True:
        buf = b""
        while len(buf) < RAW_RECORD:
            chunk = sock.recv(RAW_RECORD - len(buf))
            if not chunk:
                out.put(oneway)
                return
            buf += chunk
        oneway.append(time.monotonic() - STAMP.unpack_from(buf)[0])
        sock.sendall(buf)


def latency_bus(ctx, timing: str, n: int, channel: str, pure: bool = False,
                reuse: bool = False, relay: bool = False) -> tuple[list, list, float]:
    """Round trips between this process and an echo; and CPU s per frame of all processes.

    ``pure``: the Python per-frame path.  ``reuse``: no can.Message built in
    the timed path (the ping's is built before the clock starts, the echo sends
    back the one it received): the transport alone, as the raw echo measures it.
    ``relay``: a server that relays every frame.
    """
    server = serve_relayed(channel) if relay else None
    ready, out = ctx.Event(), ctx.Queue()
    if pure:
        os.environ[wire.PURE_ENV] = "1"  # this node, its echo and their server
    try:
        bus = EmbeddedBus(channel, timing=timing, linger=0.3)
        echo = ctx.Process(target=_bus_echo, args=(channel, timing, reuse, ready, out),
                           daemon=True)
        echo.start()
    finally:
        os.environ.pop(wire.PURE_ENV, None)
    ready.wait()
    rtt = []
    ping = _msg(0x100, b"")
    server_pid = stats(channel)["server_pid"]
    cpu0, server0 = time.process_time(), _cpu_of(server_pid)
    for i in range(n):
        time.sleep(PING_GAP_S)
        t0 = time.monotonic()
        if reuse:
            ping.data[:8] = STAMP.pack(t0)
            bus.send(ping)
        else:
            bus.send(_msg(0x100, STAMP.pack(t0)))
        m = bus.recv(5)
        assert m is not None and m.arbitration_id == 0x101, "echo lost"
        rtt.append(time.monotonic() - t0)
    cpu = time.process_time() - cpu0 + _cpu_of(server_pid) - server0
    bus.send(_msg(0x7FF, b""))
    oneway, echo_cpu = out.get(timeout=30)
    echo.join(10)
    bus.shutdown()
    if server is not None:
        server.wait(15)
    return oneway, rtt, (cpu + echo_cpu) / (2 * n)


def _raw_relay(path: str, ready) -> None:
    """A third process forwarding between two sockets: the floor of any bus server."""
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(path)
    listener.listen(2)
    ready.set()
    a, _ = listener.accept()
    b, _ = listener.accept()
    peer = {a: b, b: a}
    while True:
        for s in select.select([a, b], [], [])[0]:
            data = s.recv(1 << 16)
            if not data:
                return
            peer[s].sendall(data)


def latency_raw(ctx, n: int, tmp: str, relay: bool = False) -> tuple[list, list]:
    path = os.path.join(tmp, "echo.sock")
    ready, out = ctx.Event(), ctx.Queue()
    if relay:
        relayed = ctx.Event()
        hop = ctx.Process(target=_raw_relay, args=(path + ".r", relayed), daemon=True)
        hop.start()
        relayed.wait()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.connect(path + ".r")
        time.sleep(0.05)  # accepted first: the echo is the relay's second peer
        echo = ctx.Process(target=_raw_echo, args=(path + ".r", ready, out), daemon=True)
        echo.start()
        listener = None
    else:
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        listener.bind(path)
        listener.listen(1)
        echo = ctx.Process(target=_raw_echo, args=(path, ready, out), daemon=True)
        echo.start()
        sock, _ = listener.accept()
    ready.wait()
    rtt = []
    for i in range(n):
        time.sleep(PING_GAP_S)
        t0 = time.monotonic()
        sock.sendall(STAMP.pack(t0).ljust(RAW_RECORD, b"\0"))
        buf = b""
        while len(buf) < RAW_RECORD:
            buf += sock.recv(RAW_RECORD - len(buf))
        rtt.append(time.monotonic() - t0)
    sock.close()
    oneway = out.get(timeout=30)
    echo.join(10)
    if listener is not None:
        listener.close()
    for p in (path, path + ".r"):
        if os.path.exists(p):
            os.unlink(p)
    return oneway, rtt


# -- throughput ------------------------------------------------------------------
def _bus_receiver(channel: str, timing: str, n: int, ready, out) -> None:
    bus = EmbeddedBus(channel, timing=timing, linger=0.3)
    ready.wait()
    seqs, arrivals, late = [], [], []
    while len(seqs) < n:
        m = bus.recv(10)
        if m is None:
            break
        now = time.monotonic()
        seqs.append(SEQ.unpack_from(m.data)[0])
        arrivals.append(now)
        late.append(time.time() - m.timestamp)  # bus timestamps are epoch seconds
    bus.shutdown()
    out.put((seqs, arrivals, late))


def _raw_receiver(path: str, n: int, out) -> None:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.connect(path)
    buf, seqs, t_last = bytearray(), [], 0.0
    while len(seqs) < n:
        chunk = sock.recv(1 << 16)
        if not chunk:
            break
        buf += chunk
        k = len(buf) // RAW_RECORD
        seqs += [SEQ.unpack_from(buf, i * RAW_RECORD)[0] for i in range(k)]
        del buf[:k * RAW_RECORD]
        t_last = time.monotonic()
    out.put((seqs, t_last))


def throughput_bus(ctx, timing: str, n: int, channel: str, period: float = 0.0,
                   relay: bool = False) -> dict:
    server = serve_relayed(channel) if relay else None
    start, out = ctx.Barrier(4), ctx.Queue()
    bus = EmbeddedBus(channel, timing=timing, linger=0.3)
    rx = [ctx.Process(target=_bus_receiver, args=(channel, timing, n, start, out), daemon=True)
          for _ in range(3)]
    for p in rx:
        p.start()
    start.wait()
    time.sleep(0.2)  # all three have opened the bus
    msgs = [_msg(0x180, SEQ.pack(k)) for k in range(n)]  # one ID: arbitration keeps FIFO
    t0 = due = time.monotonic()
    for m in msgs:
        if period:  # paced like the rig's 1 kHz traffic, on absolute deadlines
            due += period
            time.sleep(max(0.0, due - time.monotonic()))
        bus.send(m)
    results = [out.get(timeout=120) for _ in rx]
    for p in rx:
        p.join(10)
    bus.shutdown()
    if server is not None:
        server.wait(15)
    lost = sum(n - len(s) for s, _, _ in results)
    in_order = all(s == list(range(n)) for s, _, _ in results)
    first = min(a[0] for _, a, _ in results)
    last = max(a[-1] for _, a, _ in results)
    late = np.concatenate([np.array(lt) for _, _, lt in results])
    bits = sum(message_bits(m).total for m in msgs[1:])
    return {"rate": n / (last - t0), "rate_first_last": (n - 1) / (last - first),
            "analytic": (n - 1) / (bits / 1e6), "lost": lost, "in_order": in_order,
            "late": late}


def throughput_raw(ctx, n: int, tmp: str) -> float:
    path = os.path.join(tmp, "stream.sock")
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(path)
    listener.listen(1)
    out = ctx.Queue()
    p = ctx.Process(target=_raw_receiver, args=(path, n, out), daemon=True)
    p.start()
    sock, _ = listener.accept()
    records = [SEQ.pack(k).ljust(RAW_RECORD, b"\0") for k in range(n)]
    t0 = time.monotonic()
    for r in records:
        sock.sendall(r)
    seqs, t_last = out.get(timeout=120)
    p.join(10)
    sock.close()
    listener.close()
    os.unlink(path)
    assert seqs == list(range(n)), "raw stream lost records"
    return n / (t_last - t0)


# -- report ------------------------------------------------------------------------
def pct(values) -> str:
    a = np.asarray(values) * 1e6
    return (f"p50 {np.percentile(a, 50):8.1f}  p99 {np.percentile(a, 99):8.1f}  "
            f"max {a.max():8.1f} us")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--short", action="store_true", help="a quick run (CI)")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved latency rounds")
    parser.add_argument("--scale", type=float, default=1.0,
                        help="pings and frames x this (a smoke run: 0.2; the table is the same)")
    args = parser.parse_args()
    if args.rounds < 1 or args.scale <= 0:
        parser.error("--rounds must be at least 1 and --scale above 0")
    pings = max(args.rounds * 10, round((300 if args.short else 10_000) * args.scale))
    n_ideal = max(500, round((10_000 if args.short else 60_000) * args.scale))
    n_bitrate = max(200, round((2_000 if args.short else 8_000) * args.scale))
    ctx = mp.get_context("spawn")
    tmp = tempfile.mkdtemp(prefix="hilrig-bench-")
    os.environ["HILRIG_RUNTIME_DIR"] = tmp  # private servers, inherited by the children

    lat: dict[str, tuple[list, list]] = {k: ([], []) for k in ("raw", "relay", "ideal",
                                                               "ideal-python", "ideal-reused",
                                                               "bitrate", "bitrate-relayed")}
    cpus: dict[str, list[float]] = {k: [] for k in lat if k not in ("raw", "relay")}
    p99s: dict[str, list[float]] = {k: [] for k in lat}  # round trip p99 of each round
    for rnd in range(args.rounds):  # interleaved rounds: drifting noise hits every contestant
        for name in lat:
            if name in ("raw", "relay"):
                ow, rtt = latency_raw(ctx, pings // args.rounds, tmp, name == "relay")
            else:
                ow, rtt, cpu = latency_bus(ctx, name.split("-")[0], pings // args.rounds,
                                           f"lat-{name}-{rnd}", pure=name.endswith("-python"),
                                           reuse=name.endswith("-reused"),
                                           relay=name.endswith("-relayed"))
                cpus[name].append(cpu)
            lat[name][0].extend(ow)
            lat[name][1].extend(rtt)
            p99s[name].append(float(np.percentile(rtt, 99)))
    print(f"latency, 2 processes, {pings} pings {PING_GAP_S * 1e3:g} ms apart, "
          f"{args.rounds} interleaved rounds (pooled percentiles)")
    for name, (ow, rtt) in lat.items():
        label = {"raw": "raw Unix-socket echo", "relay": "raw echo via a relay process"}.get(
            name, f"embedded bus, {name}")
        print(f"  {label:<26} one-way   {pct(ow)}")
        ratio = "" if name == "raw" else \
            f"   p99 = {np.median(np.divide(p99s[name], p99s['raw'])):.2f}x floor (median of rounds)"
        print(f"  {'':<26} round trip {pct(rtt)}{ratio}")
        if name in cpus:
            print(f"  {'':<26} CPU per frame, all processes: median of rounds "
                  f"{np.median(cpus[name]) * 1e6:.1f} us")
    print("  round trip p99 per round, us: " + "; ".join(
        f"{name} " + " ".join(f"{v * 1e6:.0f}" for v in vals) for name, vals in p99s.items()))
    goal = np.median(np.divide(p99s["ideal"], p99s["raw"]))
    print("  CPU per frame per round, us: " + "; ".join(
        f"{name} " + " ".join(f"{v * 1e6:.1f}" for v in vals) for name, vals in cpus.items()))
    print(f"  bitrate direct / relayed, medians of rounds: round trip p99 "
          f"{np.median(p99s['bitrate']) / np.median(p99s['bitrate-relayed']):.2f}x, CPU per frame "
          f"{np.median(cpus['bitrate']) / np.median(cpus['bitrate-relayed']):.2f}x")
    print(f"  goal: ideal round trip p99 <= 3x the raw echo's: {goal:.2f}x, "
          f"{'met' if goal <= 3 else 'NOT met'}")

    raw_rate = throughput_raw(ctx, n_ideal, tmp)
    ideal = throughput_bus(ctx, "ideal", n_ideal, "thr-ideal")
    bitrate = throughput_bus(ctx, "bitrate", n_bitrate, "thr-bitrate")
    relayed = throughput_bus(ctx, "bitrate", n_bitrate, "thr-relayed", relay=True)
    paced = throughput_bus(ctx, "bitrate", n_bitrate // 4, "paced", period=0.001)
    print("throughput, 1 sender -> 3 receivers")
    print(f"  raw Unix-socket stream, 1 -> 1          {raw_rate:10.0f} frames/s")
    print(f"  embedded bus, ideal, {n_ideal} frames    {ideal['rate']:10.0f} frames/s  "
          f"({ideal['rate'] / raw_rate:.2f}x raw; goal >= 30000)  lost {ideal['lost']}, "
          f"in order: {ideal['in_order']}")
    dev = bitrate["rate_first_last"] / bitrate["analytic"] - 1
    print(f"  embedded bus, bitrate 1 Mbit/s, {n_bitrate} frames "
          f"{bitrate['rate_first_last']:9.0f} frames/s  beside analytic "
          f"{bitrate['analytic']:.0f} ({100 * dev:+.2f} %; goal within 2 %)  lost "
          f"{bitrate['lost']}, in order: {bitrate['in_order']}")
    dev = relayed["rate_first_last"] / relayed["analytic"] - 1
    print(f"  embedded bus, bitrate relayed, {n_bitrate} frames "
          f"{relayed['rate_first_last']:9.0f} frames/s  beside analytic "
          f"{relayed['analytic']:.0f} ({100 * dev:+.2f} %)  lost "
          f"{relayed['lost']}, in order: {relayed['in_order']}")
    print("bitrate timing: delivery after the modelled end of frame (3 receivers, back to back)")
    print(f"  back to back, ~8000 frames/s   lateness {pct(bitrate['late'])}")
    print(f"  back to back, relayed          lateness {pct(relayed['late'])}")
    print(f"  paced, 1 frame per ms          lateness {pct(paced['late'])}  lost {paced['lost']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
