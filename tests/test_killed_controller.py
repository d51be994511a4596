"""kill -9 of the controller in a real-time rig: the device reaches fail-safe in time, on record.

Separate processes on the embedded bus (bus server, recorder, device, controller), as
``rig run`` starts them.  The latency is measured on the recording: the last command
frame's bus timestamp to the watchdog EMCY frame's.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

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


def test_kill_9_controller_device_fail_safe(tmp_path, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", str(ROOT))
    chan = ["--channel", f"kill{os.getpid()}"]
    path = tmp_path / "killed.mcap"
    kids: list[Child] = []

    def start(name: str, *args: str) -> Child:
        child = Child(name, rig_argv(*args), tmp_path / f"{name}.log")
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
        controller.wait(5)
        # the EMCY, then two status frames after it (10 Hz) to show the fail-safe state
        wait_frames(chan[1], proto.emcy.frame_id, emcy_before + 1, "EMCY", watch=[device])
        status_now = _count(chan[1], proto.status.frame_id)
        wait_frames(chan[1], proto.status.frame_id, status_now + 2, "status", watch=[device])
        assert device.alive(), device.tail()  # the device survives its controller
        device.stop()
        recorder.stop()
    finally:
        for child in reversed(kids):
            child.stop()
    frames = list(read_messages(path, truncation=Truncation.STOP))
    commands = [m for m in frames if m.arbitration_id == proto.command.frame_id]
    emcy = [m for m in frames if m.arbitration_id == proto.emcy.frame_id
            and int(proto.emcy.decode(bytes(m.data))["FaultCode"]) == FaultCode.WATCHDOG]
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
