"""``kill -9`` of ``rig record`` mid-run on the embedded bus: the file keeps all but the last 0.5 s.

The recorder flushes every 0.1 s (tests/test_recording_flush.py shows that on a fake clock); here,
end to end on the wall clock, a frame also waits in the bus and in the recorder's batch before it
is written, and on a loaded machine the recorder may run late by tens of ms, so the bound is 0.5 s.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import can

from conftest import timeout_scale, wait_bus, wait_for
from rig.bus import open_bus
from rig.recording.reader import Truncation, iter_recorded, read_messages, recover
from rig.recording.topics import RAW_TOPIC


def test_kill_9_of_the_recorder_loses_at_most_half_a_second(tmp_path):
    channel = f"kill{os.getpid()}"
    path = tmp_path / "k.mcap"
    server = subprocess.Popen([sys.executable, "-m", "rig.cli.main", "bus", "serve", "--channel", channel,
                               "--bus-timing", "ideal"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    recorder = None
    try:
        wait_bus(channel, server)
        recorder = subprocess.Popen([sys.executable, "-m", "rig.cli.main", "record", "--channel", channel,
                                     "--out", str(path), "--devices", "hydraulic", "--quiet"],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        # the recorder opens the bus before it creates its file: the file means it hears every frame
        wait_for(path.exists, "the recorder's file", 30.0, watch=[recorder])
        sent_at: list[float] = []
        with open_bus(channel=channel, timing="ideal") as bus:
            t0 = time.monotonic()
            k = 0
            while time.monotonic() - t0 < 2.0:  # 1 kHz of numbered frames
                bus.send(can.Message(arbitration_id=0x123, data=k.to_bytes(4, "little"), is_extended_id=False))
                sent_at.append(time.monotonic())
                k += 1
                time.sleep(0.001)
            os.kill(recorder.pid, signal.SIGKILL)
            killed_at = time.monotonic()
            recorder.wait(5)
    finally:
        for proc in (recorder, server):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                # an ideal-timing server runs SCHED_IDLE: with every core busy its exit is slow
                proc.wait(60 * timeout_scale())
    got = [int.from_bytes(bytes(m.data), "little")
           for m in read_messages(path, truncation=Truncation.STOP) if m.arbitration_id == 0x123]
    assert got == list(range(len(got))), "frames read back are a gapless prefix"
    last_sent_before_kill = max(i for i, t in enumerate(sent_at) if t <= killed_at)
    lost_s = sent_at[last_sent_before_kill] - sent_at[got[-1]]
    print(f"sent {len(sent_at)}, read back {len(got)}, lost the last {lost_s * 1e3:.0f} ms")
    assert lost_s <= 0.5
    kept = recover(path, tmp_path / "fixed.mcap")
    assert kept >= len(got)
    assert sum(1 for _ in iter_recorded(tmp_path / "fixed.mcap", topics=(RAW_TOPIC,))) >= len(got)
