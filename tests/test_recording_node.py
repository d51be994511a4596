"""The passive recorder node: every frame seen, events, timing, crash safety."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from rig.bus.bitlen import message_bits
from rig.errors import RecordingError
from rig.recording import SignalDecoders, Truncation, iter_recorded, read_messages
from rig.recording.node import record
from rig.recording.timing import PassiveTiming

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "firmware_sim" / "hydraulic" / "hydraulic.dbc"


def _virtual_pair(channel: str) -> tuple[can.BusABC, can.BusABC]:
    return (can.Bus(interface="virtual", channel=channel),
            can.Bus(interface="virtual", channel=channel))


def test_records_every_frame_events_and_timing(tmp_path):
    rx, tx = _virtual_pair(f"node-{os.getpid()}")
    n = 1500
    stop = threading.Event()

    def send() -> None:
        for i in range(n):
            tx.send(can.Message(arbitration_id=0x181 if i % 2 == 0 else 0x201,
                                data=bytes([0, i % 15]) + i.to_bytes(4, "little") +
                                (b"\x00" if i % 2 == 0 else b""), is_extended_id=False))
            if i % 20 == 0:
                time.sleep(0.001)
        time.sleep(0.3)
        stop.set()

    events = io.StringIO('{"kind": "settings", "source": "rig", "text": "law bc-td", '
                         '"detail": {"law": "bc-td"}}\nnot json\n')
    sender = threading.Thread(target=send)
    sender.start()
    try:
        summary = record(rx, tmp_path / "r.mcap", decoders=SignalDecoders.from_dbc("hydraulic", DBC),
                         stop_event=stop, events_in=events, window_s=0.2)
    finally:
        sender.join()
        rx.shutdown()
        tx.shutdown()
    assert summary.frames_seen == summary.frames_written == n
    raw = list(read_messages(summary.path))
    assert [int.from_bytes(m.data[2:6], "little") for m in raw] == list(range(n))
    topics: dict[str, list] = {}
    for rec in iter_recorded(summary.path):
        topics.setdefault(rec.topic, []).append(rec.decode())
    assert len(topics["/can/hydraulic/HYD_Sensors"]) == len(topics["/can/hydraulic/HYD_Command"]) == n // 2
    kinds = [e.kind for e in topics["/rig/events"]]
    assert kinds[0] == "start" and kinds[-1] == "stop"
    assert "settings" in kinds and "bad-event" in kinds
    run_rows = [r for r in topics["/rig/timing"] if r.scope == "run"]
    bus_row = next(r for r in run_rows if r.device == "")
    dev_row = next(r for r in run_rows if r.device == "hydraulic")
    assert bus_row.frames == n
    assert dev_row.sensor_frames == dev_row.command_frames == n // 2
    assert dev_row.round_trip_max_us > 0
    assert any(r.scope == "window" for r in topics["/rig/timing"])


def test_protocol_decoding_and_e2e_errors_seen(tmp_path):
    protocol = pytest.importorskip("rig.protocol")
    proto = protocol.load_protocol("gyro", node_id=2)
    rx, tx = _virtual_pair(f"e2e-{os.getpid()}")
    counters = [0, 1, 2, 2, 3, 7, 8]  # one repeat, one jump of 3 lost frames
    stop = threading.Event()
    try:
        for c in counters:
            tx.send(can.Message(arbitration_id=proto.sensors.frame_id, is_extended_id=False,
                                data=proto.sensors.encode({"PosX": 0.25, "PosY": -0.5}, counter=c)))
        tx.send(can.Message(arbitration_id=proto.sensors.frame_id, data=b"\x00\x01",
                            is_extended_id=False))  # wrong DLC: raw only
        threading.Timer(0.5, stop.set).start()
        summary = record(rx, tmp_path / "e2e.mcap", devices="gyro", stop_event=stop)
    finally:
        rx.shutdown()
        tx.shutdown()
    assert summary.frames_written == len(counters) + 1
    assert summary.decoded == len(counters) and summary.decode_errors == 1
    got = {}
    for rec in iter_recorded(summary.path):
        got.setdefault(rec.topic, []).append(rec.decode())
    assert [m.PosX for m in got["/can/gyro/GYR_Sensors"]] == [0.25] * len(counters)
    run = next(r for r in got["/rig/timing"] if r.scope == "run" and r.device == "gyro")
    assert run.e2e_errors == 3 and run.lost_frames == 3  # repeat, jump, short frame


def test_idle_recorder_sleeps(tmp_path):
    rx, tx = _virtual_pair(f"idle-{os.getpid()}")
    try:
        cpu0 = time.process_time()
        summary = record(rx, tmp_path / "idle.mcap", decoders=SignalDecoders([]), duration=1.0)
        cpu = time.process_time() - cpu0
    finally:
        rx.shutdown()
        tx.shutdown()
    assert summary.frames_seen == 0
    assert cpu < 0.25, f"an idle recorder used {cpu:.3f} s CPU in 1 s"


@pytest.mark.parametrize("period_ns,rt_ns", [(1_000_000, 300_000), (2_000_000, 1_250_000)])
def test_passive_timing_from_bus_timestamps(period_ns, rt_ns):
    timing = PassiveTiming({0x181: "hydraulic"}, {0x201: "hydraulic"}, bitrate=1_000_000)
    t0 = 10**18
    sensor, command = b"\x11\x22\x33\x44\x55\x66\x77", b"\x01\x02\x03\x04"
    for k in range(100):
        t = t0 + k * period_ns
        timing.observe(t, 0x181, sensor, dlc=7)
        timing.observe(t + rt_ns, 0x201, command, dlc=4)
    end = t0 + 100 * period_ns
    bus, dev = timing.run(end)
    assert dev["period_p50_us"] == pytest.approx(period_ns / 1e3)
    assert dev["jitter_max_us"] == pytest.approx(0.0)
    assert dev["round_trip_p50_us"] == dev["round_trip_max_us"] == pytest.approx(rt_ns / 1e3)
    exact = 100 * sum(message_bits(can.Message(arbitration_id=i, data=d, is_extended_id=False)).total
                      for i, d in ((0x181, sensor), (0x201, command)))
    load = exact / 1e6 / ((end - t0) / 1e9)
    assert bus["bus_load"] <= load <= bus["bus_load_worst"]
    assert bus["frames"] == 200


@pytest.mark.parametrize("every", [1, 7, 250, None])
def test_a_runs_timing_does_not_depend_on_its_windows(every):
    """Each frame is counted once, in its window; the run is its windows folded: the same rows
    whether windows closed after every frame, now and then, or never."""
    def rows(every):
        timing = PassiveTiming({0x181: "hydraulic", 0x182: "gyro"}, {0x201: "hydraulic", 0x202: "gyro"},
                               e2e_check=lambda fid, data: (data[0] != 0xEE, data[0] == 0xEE))
        t = 10**18
        for k in range(1_000):
            t += 1_000_000 + (k * 7919) % 50_000
            for fid, rt in ((0x181, 0), (0x201, 180_000 + k % 13 * 1000), (0x182, 5), (0x202, 400_000),
                            (0x701, 410_000)):
                timing.observe(t + rt, fid, bytes([0xEE if k % 97 == 0 else k % 200]) * 4, dlc=4)
                if every and k % every == 0:
                    timing.window(t + rt)
        return timing.run(t + 500_000)
    assert rows(every) == rows(None)
    got = {r["device"]: r for r in rows(every)}
    assert got[""]["frames"] == 5_000 and got["hydraulic"]["sensor_frames"] == 1_000
    assert got["gyro"]["e2e_errors"] == 2 * 11  # sensor and command frames of every 97th tick
    assert got["hydraulic"]["round_trip_max_us"] == pytest.approx(192.0)


KILL_SCRIPT = r"""
import os, sys, threading, time
sys.path.insert(0, sys.argv[2])
from rig.lean import keep_mf4_out
keep_mf4_out()  # started as the recorder process is
import can
from rig.recording import SignalDecoders
from rig.recording.node import record
rx = can.Bus(interface="virtual", channel="kill")
tx = can.Bus(interface="virtual", channel="kill")
def send():
    i = 0
    while True:
        tx.send(can.Message(arbitration_id=0x181, data=i.to_bytes(8, "little"), is_extended_id=False))
        os.write(1, b"%d %d\n" % (i, time.time_ns()))
        i += 1
        time.sleep(0.0005)
threading.Thread(target=send, daemon=True).start()
record(rx, sys.argv[1], decoders=SignalDecoders([]))
"""


@pytest.mark.realtime
def test_kill_9_loses_at_most_half_a_second(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, str(path), str(ROOT)],
                            stdout=subprocess.PIPE)
    assert proc.stdout is not None
    lines = []
    t_end = time.monotonic() + 20
    while time.monotonic() < t_end:
        lines.append(proc.stdout.readline())
        if len(lines) >= 2500:  # >1 s of frames at up to 2 kHz
            break
    os.kill(proc.pid, signal.SIGKILL)
    rest, _ = proc.communicate(timeout=10)
    lines += rest.splitlines()
    sent = [tuple(map(int, line.split())) for line in lines if line.strip()]
    last_seq, last_t = sent[-1]
    with pytest.raises(RecordingError, match="no footer|truncated"):
        list(read_messages(path))  # the footer is missing: strict reading refuses it
    got = list(read_messages(path, truncation=Truncation.STOP))
    assert got, "nothing readable after kill -9"
    seqs = [int.from_bytes(m.data, "little") for m in got]
    assert seqs == list(range(len(seqs)))  # a gapless prefix
    lost_s = (last_t - int(got[-1].timestamp * 1e9)) / 1e9
    print(f"kill -9: sent {last_seq + 1}, read back {len(seqs)}, last read {lost_s:.3f} s "
          f"before the last sent")
    assert lost_s <= 0.5


def test_batches_fit_the_receive_queue_of_a_full_bus():
    """100 ms batches where the queue holds four of them on a bus full of the shortest frames;
    shorter ones on a shallow SocketCAN buffer (an unprivileged user's 2 x rmem_max); 10 ms on a
    bus that does not say how deep its queue is."""
    from rig.bus.bitlen import frame_bits
    from rig.bus.embedded.client import EmbeddedBus
    from rig.recording.kernelq import QueueInfo
    from rig.recording.node import BATCH_S, QUEUE_MARGIN, SHORT_BATCH_S, batch_seconds

    fastest = 1e6 / frame_bits(0, b"").total
    assert batch_seconds(EmbeddedBus, None, 1e6) == BATCH_S
    assert EmbeddedBus.receive_queue_frames >= QUEUE_MARGIN * BATCH_S * fastest
    shallow = QueueInfo(queued_bytes=0, rcvbuf_bytes=2 * 212_992, drops=0)
    b = batch_seconds(object(), shallow, 1e6)
    assert 0.001 < b < BATCH_S and b * fastest * QUEUE_MARGIN <= shallow.frames
    assert batch_seconds(object(), shallow, 125_000) == pytest.approx(b * 8) or \
        batch_seconds(object(), shallow, 125_000) == BATCH_S  # a slower bus fills it slower
    assert batch_seconds(object(), QueueInfo(0, 32 << 20, 0), 1e6) == BATCH_S
    assert batch_seconds(object(), None, 1e6) == SHORT_BATCH_S
