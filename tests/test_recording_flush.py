"""The recorder's crash bound on a fake clock: what a kill can lose is at most one flush interval.

The wall-clock kills (test_recorder_kill.py, test_recording_node.py) add the bus and the
scheduler; this is the writer's own guarantee, exact and independent of the machine's load.
"""

from __future__ import annotations

import can

from rig.recording import McapRecorder, Truncation, read_messages

INTERVAL_NS = 100_000_000  # the recorder's default flush interval


def _frame(k: int) -> can.Message:
    return can.Message(arbitration_id=0x123, data=k.to_bytes(4, "little"), is_extended_id=False,
                       timestamp=1.0 + k * 1e-3)


def _on_disk(path) -> list[int]:
    """Frames a reader finds in the file as it is now: what survives a kill -9 at this moment."""
    return [int.from_bytes(bytes(m.data), "little")
            for m in read_messages(path, truncation=Truncation.STOP)]


def test_a_kill_loses_at_most_one_flush_interval(tmp_path):
    now = [0]
    path = tmp_path / "f.mcap"
    rec = McapRecorder(path, flush_interval_ns=INTERVAL_NS, clock=lambda: now[0]).open()
    try:
        for k in range(500):  # 0.5 s of 1 kHz frames, 1 ms of fake time apart
            now[0] = k * 1_000_000
            rec.write_frame(_frame(k))
            if k % 7:
                continue  # a kill every 7 ms: at many phases of the 100 ms interval
            kept = _on_disk(path)
            assert kept == list(range(len(kept)))  # a gapless prefix
            lost_ns = now[0] - (kept[-1] * 1_000_000 if kept else 0)
            assert lost_ns <= INTERVAL_NS, (k, len(kept))
    finally:
        rec.close()
    assert _on_disk(path) == list(range(500))


def test_no_flush_before_the_interval(tmp_path):
    """Flushes are paced by the interval, not by each frame (small chunks, few writes)."""
    now = [0]
    path = tmp_path / "g.mcap"
    rec = McapRecorder(path, flush_interval_ns=INTERVAL_NS, clock=lambda: now[0]).open()
    try:
        for k in range(50):
            now[0] = k * 1_000_000
            rec.write_frame(_frame(k))
        assert _on_disk(path) == []  # 49 ms: the chunk in progress is still in memory
        now[0] = INTERVAL_NS
        rec.write_frame(_frame(50))
        assert _on_disk(path) == list(range(51))
    finally:
        rec.close()
