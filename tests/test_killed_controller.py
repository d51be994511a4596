"""kill -9 of the controller in a real-time rig: the device reaches fail-safe in time, on record.

Separate processes on the embedded bus (bus server, recorder, device, controller), as
``rig run`` starts them.  The latency is measured on the recording: the last command
frame's bus timestamp to the watchdog EMCY frame's.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from conftest import bus_stats, wait_bus, wait_for, wait_frames
from rig.realtime.processes import Child, rig_argv
from rig.protocol import load_protocol
from rig.recording.reader import Truncation, read_messages
from rig.states import FaultCode

ROOT = Path(__file__).resolve().parents[1]
WATCHDOG_MS = 20  # the rig's default
# The watchdog must fire, and not before its time; how soon after is a scheduling figure. Its
# design figure is watchdog + 1 tick + the EMCY's 0.135 ms wire time (20.85 and 21.14 ms measured
# here); with another job on a core the device's and the bus server's wake-ups come late by a
# scheduler slice or more (21.67 ms seen), so the test allows 50 ms: a few slices of a loaded
# 2-core machine, and still a watchdog that fires within a few ticks, not one that never fires.
LATE_MS = 50.0


# A host stall longer than the watchdog trips it before the kill (seen under load: the board is
# then fail-safe already, and the kill changes nothing it could report); such a run is started
# again, judged on its recording, and only a rig that never gets past it fails.
ATTEMPTS = 3


def _killed_run(tmp_path: Path, attempt: int) -> tuple[Path, float, bool]:
    """A rig on a channel of its own, its controller killed once 1000 commands went out.

    Returns the recording, the epoch time of the kill, and whether the watchdog EMCY was seen on
    the bus after it.
    """
    chan = ["--channel", f"kill{os.getpid()}x{attempt}"]
    path = tmp_path / f"killed-{attempt}.mcap"
    kids: list[Child] = []

    def start(name: str, *args: str) -> Child:
        child = Child(name, rig_argv(*args), tmp_path / f"{name}-{attempt}.log")
        kids.append(child)
        return child.start()

    proto = load_protocol("hydraulic")
    try:
        server = start("bus", "bus", "serve", *chan)
        wait_bus(chan[1], server)
        recorder = start("recorder", "record", *chan, "--out", str(path), "--devices", "hydraulic", "--quiet")
        # the recorder opens the bus before it creates its file: the file means it hears every frame
        wait_for(path.exists, "the recorder's file", 30.0, watch=[recorder])
        device = start("device", "device", "hydraulic", *chan, "--watchdog-ms", str(WATCHDOG_MS),
                       "--quiet")
        controller = start("controller", "control", "hydraulic", *chan, "--duration", "60",
                           "--quiet")
        wait_frames(chan[1], proto.command.frame_id, 1000, "command", watch=[device, controller])
        emcy_before = _count(chan[1], proto.emcy.frame_id)
        os.kill(controller.pid, signal.SIGKILL)
        killed = time.time()
        controller.wait(5)
        # the EMCY, then two status frames after it (10 Hz) to show the fail-safe state
        try:
            wait_frames(chan[1], proto.emcy.frame_id, emcy_before + 1, "EMCY", watch=[device])
        except AssertionError:
            if not device.alive():
                raise
            return path, killed, False  # the recording says whether the board had tripped before
        status_now = _count(chan[1], proto.status.frame_id)
        wait_frames(chan[1], proto.status.frame_id, status_now + 2, "status", watch=[device])
        assert device.alive(), device.tail()  # the device survives its controller
        device.stop()
        recorder.stop()
    finally:
        for child in reversed(kids):
            child.stop()
    return path, killed, True


def test_kill_9_controller_device_fail_safe(tmp_path, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", str(ROOT))
    proto = load_protocol("hydraulic")
    tripped_early = []
    for attempt in range(ATTEMPTS):
        path, killed, seen = _killed_run(tmp_path, attempt)
        frames = list(read_messages(path, truncation=Truncation.STOP))
        emcy = [m for m in frames if m.arbitration_id == proto.emcy.frame_id
                and int(proto.emcy.decode(bytes(m.data))["FaultCode"]) == FaultCode.WATCHDOG]
        if any(m.timestamp < killed for m in emcy):
            tripped_early.append(f"attempt {attempt}: watchdog EMCY at {min(m.timestamp for m in emcy) - killed:+.3f} s "
                                 "from the kill")
            continue
        assert seen, "no watchdog EMCY on the bus after the kill"
        break
    else:
        pytest.fail(f"the watchdog tripped before the kill in all {ATTEMPTS} runs: {tripped_early}")
    print("runs started again after a trip before the kill:", tripped_early or "none")
    commands = [m for m in frames if m.arbitration_id == proto.command.frame_id]
    assert len(commands) > 500, "the controller ran before it was killed"
    emcy = [m for m in emcy if m.timestamp > commands[-1].timestamp]
    assert emcy, "the recording shows the watchdog EMCY after the last command"
    latency_ms = (emcy[0].timestamp - commands[-1].timestamp) * 1e3
    print(f"last command -> watchdog EMCY: {latency_ms:.2f} ms (watchdog {WATCHDOG_MS} ms)")
    # not early: the device counts from the command's arrival, a tick of 1 ms after its bus stamp
    assert WATCHDOG_MS - 1 <= latency_ms <= WATCHDOG_MS + LATE_MS
    status = [proto.status.decode(bytes(m.data)) for m in frames
              if m.arbitration_id == proto.status.frame_id and m.timestamp > emcy[0].timestamp]
    assert status and all(s["FailSafe"] == 1 and s["Enabled"] == 0 for s in status)


def _count(channel: str, frame_id: int) -> int:
    stats = bus_stats(channel)
    assert stats is not None, f"the bus server of {channel!r} went away"
    return stats["per_id"].get(f"0x{frame_id:03X}", 0)
