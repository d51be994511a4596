"""``rig replay``: offline through a controller (bit-identical or a diff), and onto a bus with timing."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import timeout_scale, wait_bus, wait_for
from rig.cli.main import main
from rig.sim.lockstep import run_lockstep
from rig.recording import McapRecorder, SignalDecoders
from rig.recording.reader import Truncation, read_messages
from rig.registry import side_ids
from rig.sim.replay import read_frames


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A lockstep run of the servo valve board written as a recording, 1 ms per tick."""
    path = tmp_path_factory.mktemp("rec") / "lockstep.mcap"
    res = run_lockstep("hydraulic", "bc-td", "test2", duration=0.5, keep_frames=True)
    with McapRecorder(path, decoders=SignalDecoders.for_devices({"hydraulic": 1})) as rec:
        rec.write_event("settings", "run settings", source="test",
                        detail={"device": "hydraulic", "controller": "bc-td", "scenario": "test2"})
        for m in res.frames:
            rec.write_frame(m, timestamp_ns=int(round((100.0 + m.timestamp) * 1e9)))
    return path


def test_through_the_same_controller_is_bit_identical(recording, capsys):
    assert main(["replay", str(recording), "--through-controller"]) == 0
    out = capsys.readouterr().out
    assert "bit-identical to the recording" in out and "differing: 0" in out


def test_through_another_controller_gives_a_diff_summary(recording, capsys):
    assert main(["replay", str(recording), "--through-controller", "pi"]) == 0
    out = capsys.readouterr().out
    assert "bit-identical" not in out and "max |difference| SpoolCmd" in out


@pytest.mark.realtime
def test_onto_a_bus_with_the_recorded_timing(recording, tmp_path):
    channel = f"replay{os.getpid()}"
    out = tmp_path / "again.mcap"
    server = subprocess.Popen([sys.executable, "-m", "rig.cli.main", "bus", "serve", "--channel", channel,
                               "--bus-timing", "ideal"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    recorder = None
    ids = side_ids("hydraulic")["device"]
    original = [m for m in read_frames(recording) if m.arbitration_id in ids]
    try:
        wait_bus(channel, server)
        recorder = subprocess.Popen([sys.executable, "-m", "rig.cli.main", "record", "--channel", channel,
                                     "--out", str(out), "--quiet"], stdout=subprocess.DEVNULL,
                                    stderr=subprocess.DEVNULL)
        # the recorder opens the bus before it creates its file: the file means it hears every frame
        wait_for(out.exists, "the recorder's file", 30.0, watch=[recorder])
        started = time.monotonic()
        assert main(["replay", str(recording), "--onto-bus", "--side", "device", "--channel", channel,
                     "--bus-timing", "ideal"]) == 0
        replay_s = time.monotonic() - started
        # frames in flight reach the file: it is flushed every 0.1 s while the recorder runs
        wait_for(lambda: len(list(read_messages(out, truncation=Truncation.STOP))) >= len(original),
                 f"{len(original)} frames in the recording", 30.0, watch=[recorder], poll=0.2)
    finally:
        for proc in (recorder, server):
            if proc is not None:
                proc.send_signal(signal.SIGINT)
                # an ideal-timing server runs SCHED_IDLE: with every core busy its exit is slow
                proc.wait(60 * timeout_scale())
    again = list(read_messages(out))
    assert [bytes(m.data) for m in again] == [bytes(m.data) for m in original]
    # the recorded timing, not a blast: no frame goes out before its recorded offset, so the replay
    # lasts at least the recording's span. A lower bound: load only makes it longer (a replay
    # stalled past its schedule catches up, so gaps on a loaded machine are no figure to assert).
    span_s = original[-1].timestamp - original[0].timestamp
    assert span_s > 0.2 and replay_s >= span_s, (replay_s, span_s)
