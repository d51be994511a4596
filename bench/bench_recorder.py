"""Recorder benchmark: frames per second written, beside a 1 Mbit/s bus and a raw mcap writer.

Figures, measured in the same run:
- write rate of ``McapRecorder.write_frame`` (raw protobuf + decoded signals of
  the three devices), frames/s of CPU-bound writing;
- the baseline: the same frames through mcap's ``Writer`` as packed bytes (no
  protobuf, no decoding), same chunking and compression;
- the maximum frame rate of a 1 Mbit/s classic bus for this frame mix (worst-case
  stuffing; ~7,400/s for 8-byte frames, ~9,000/s for the rig's 4..7-byte ones);
- the MCAP writer alone, per message: the recorder's ``ChunkedWriter`` against mcap's
  ``Writer`` on the same records (the raw frame and its decoded signals, as the recorder
  serialises them), same chunk size, compression and flushing, in interleaved rounds
  (CPU time, every round and the median);
- a sustained run: frames offered on a python-can virtual bus at a fixed rate
  by a sender thread, recorded by ``record()``; frames lost (sent - recorded)
  and how long after the last frame the recorder had caught up.

Usage: ``python bench/bench_recorder.py [--frames 60000] [--rate 9000] [--seconds 5]``
"""

from __future__ import annotations

import argparse
import os
import random
import statistics
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

import common  # noqa: F401  (the checkout on sys.path; started as the rig's own processes)
import can  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

from mcap.writer import Writer  # noqa: E402

from rig.bus.bitlen import worst_case_bits  # noqa: E402
from rig.recording import McapRecorder, SignalDecoders  # noqa: E402
from rig.recording.mcapfile import ChunkedWriter  # noqa: E402
from rig.recording.node import record  # noqa: E402
from rig.recording.signals import DEFAULT_NODES  # noqa: E402


def decoders() -> tuple[SignalDecoders, str]:
    """rig.protocol's compiled codecs where they exist, else cantools on the DBC files."""
    try:
        return SignalDecoders.for_devices(DEFAULT_NODES), "rig.protocol"
    except ImportError:
        parts = [SignalDecoders.from_dbc(d, ROOT / "firmware_sim" / d / f"{d}.dbc")
                 for d in DEFAULT_NODES]
        return SignalDecoders([e for p in parts for e in p.entries()]), "cantools (DBC)"


def frames(n: int, dec: SignalDecoders, seed: int = 0) -> list[can.Message]:
    """The rig's traffic mix: sensors and commands of all three devices, random payloads."""
    rng = random.Random(seed)
    kinds = sorted((e.frame_id, getattr(e.codec, "length", 8)) for e in dec.entries()
                   if e.role in ("sensors", "command"))
    t0 = time.time()
    return [can.Message(timestamp=t0 + i * 1e-4, arbitration_id=kinds[i % len(kinds)][0],
                        data=rng.randbytes(kinds[i % len(kinds)][1]), is_extended_id=False)
            for i in range(n)]


def bench_recorder(msgs: list[can.Message], dec: SignalDecoders, path: str) -> tuple[float, int]:
    t = time.perf_counter()
    with McapRecorder(path, decoders=dec) as rec:
        for m in msgs:
            rec.write_frame(m)
    return len(msgs) / (time.perf_counter() - t), rec.decoded


def bench_raw(msgs: list[can.Message], path: str) -> float:
    pack = struct.Struct("<QIB").pack
    t = time.perf_counter()
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=64 * 1024)
        w.start()
        ch = w.register_channel("/can/raw", "", w.register_schema("raw", "", b""))
        last_flush = time.monotonic_ns()
        for i, m in enumerate(msgs):
            ts = int(m.timestamp * 1e9)
            w.add_message(ch, ts, pack(ts, m.arbitration_id, m.dlc) + bytes(m.data), ts, i)
            now = time.monotonic_ns()
            if now - last_flush >= 100_000_000:  # the same 100 ms flushing as the recorder
                w.flush()
                last_flush = now
        w.finish()
    return len(msgs) / (time.perf_counter() - t)


def recorded_records(msgs: list[can.Message], dec: SignalDecoders, path: str) -> list[tuple[int, int, bytes]]:
    """(channel id, log time, data) of every message the recorder wrote for ``msgs``."""
    from mcap.reader import make_reader
    with McapRecorder(path, decoders=dec) as rec:
        for m in msgs:
            rec.write_frame(m)
    with open(path, "rb") as f:
        return [(c.id, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()
                if c.topic.startswith("/can/")]


def bench_writers(records: list[tuple[int, int, bytes]], path: str, rounds: int) -> dict[str, list[float]]:
    """CPU us per message of each writer, rounds interleaved (the order alternates)."""
    from mcap.writer import CompressionType
    every = 400  # messages between flushes: the recorder's 100 ms at 2 frames a ms, 2 messages each
    channels = sorted({ch for ch, _, _ in records})
    out: dict[str, list[float]] = {"ChunkedWriter": [], "mcap Writer": []}

    def one(name: str) -> float:
        with open(path, "wb") as f:
            if name == "mcap Writer":
                w = Writer(f, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
                add = lambda ch, t, d, i: w.add_message(ch, t, d, t, i)  # noqa: E731
            else:
                w = ChunkedWriter(f, chunk_size=64 * 1024, compression="zstd")
                add = w.add_message
            w.start()
            schema = w.register_schema("s", "protobuf", b"")
            for i in range(max(channels)):
                w.register_channel(f"/c{i}", "protobuf", schema)
            c = time.process_time()
            for i, (ch, t, d) in enumerate(records):
                add(ch, t, d, i)
                if i % every == every - 1:
                    w.flush()
            w.finish()
            return (time.process_time() - c) / len(records) * 1e6

    for r in range(rounds):
        for name in (sorted(out) if r % 2 == 0 else sorted(out, reverse=True)):
            out[name].append(one(name))
    return out


def bench_sustained(rate: float, seconds: float, dec: SignalDecoders, path: str) -> dict:
    channel = f"bench-{os.getpid()}"
    rx = can.Bus(interface="virtual", channel=channel)
    tx = can.Bus(interface="virtual", channel=channel)
    msgs = frames(int(rate * seconds), dec, seed=1)
    stop = threading.Event()
    result: dict = {}

    def send() -> None:
        period = 1.0 / rate
        t0 = time.perf_counter()
        batch = max(1, int(rate / 1000))  # wake once per ms, send a ms worth of frames
        for i in range(0, len(msgs), batch):
            for m in msgs[i:i + batch]:
                tx.send(m)
            delay = t0 + (i + batch) * period - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        result["send_end"] = time.perf_counter()
        result["sent"] = len(msgs)
        while getattr(rx, "queue", None) is not None and not rx.queue.empty():
            time.sleep(0.005)
        result["caught_up"] = time.perf_counter()
        stop.set()

    sender = threading.Thread(target=send)
    cpu0 = time.process_time()
    sender.start()
    summary = record(rx, path, decoders=dec, stop_event=stop)
    sender.join()
    cpu = time.process_time() - cpu0
    rx.shutdown()
    tx.shutdown()
    return {"sent": result["sent"], "recorded": summary.frames_written,
            "lag_s": result["caught_up"] - result["send_end"], "cpu_s": cpu,
            "wall_s": summary.seconds}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60_000)
    ap.add_argument("--rate", type=float, default=9_000.0, help="sustained run: frames/s offered")
    ap.add_argument("--seconds", type=float, default=5.0, help="sustained run: duration")
    ap.add_argument("--rounds", type=int, default=5, help="writer comparison: interleaved rounds")
    args = ap.parse_args()
    dec, source = decoders()
    msgs = frames(args.frames, dec)
    mean_bits = sum(worst_case_bits(len(m.data)).total for m in msgs) / len(msgs)
    bus_max = 1e6 / mean_bits
    with tempfile.TemporaryDirectory() as tmp:
        rec_fps, decoded = bench_recorder(msgs, dec, os.path.join(tmp, "rec.mcap"))
        raw_fps = bench_raw(msgs, os.path.join(tmp, "raw.mcap"))
        writers = bench_writers(recorded_records(msgs, dec, os.path.join(tmp, "w.mcap")),
                                os.path.join(tmp, "w2.mcap"), args.rounds)
        sus = bench_sustained(args.rate, args.seconds, dec, os.path.join(tmp, "sus.mcap"))
    print(f"decoding with {source}; {args.frames} frames (the rig's sensor and command "
          f"frames of 3 devices), {decoded} decoded")
    print(f"{'figure':44s} {'value':>12s} {'ratio':>8s}")
    print(f"{'recorder write rate (raw+decoded), frames/s':44s} {rec_fps:12.0f}")
    print(f"{'baseline: mcap raw writer, frames/s':44s} {raw_fps:12.0f} {rec_fps / raw_fps:8.2f}"
          "  (recorder / raw)")
    print(f"{'1 Mbit/s bus maximum, this mix, worst stuffing':44s} {bus_max:12.0f} "
          f"{rec_fps / bus_max:8.2f}  (recorder / bus)")
    ours, theirs = (statistics.median(writers[k]) for k in ("ChunkedWriter", "mcap Writer"))
    for name, values in writers.items():
        print(f"MCAP writer {name:13s} CPU per message, {len(values)} interleaved rounds: "
              + ", ".join(f"{v:.2f}" for v in values) + f" us; median {statistics.median(values):.2f} us")
    print(f"{'ChunkedWriter / mcap Writer, per message':44s} {ours / theirs:12.3f}")
    lost = sus["sent"] - sus["recorded"]
    print(f"sustained at {args.rate:.0f} frames/s for {args.seconds:.0f} s on a virtual bus: "
          f"sent {sus['sent']}, recorded {sus['recorded']}, lost {lost}, caught up "
          f"{sus['lag_s'] * 1e3:.0f} ms after the last frame, CPU {sus['cpu_s']:.2f} s "
          f"(sender + recorder) in {sus['wall_s']:.2f} s")
    return 0 if lost == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
