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

from rig.processes import Child, rig_argv
from rig.protocol import load_protocol
from rig.recording.reader import Truncation, read_messages
from rig.states import FaultCode

ROOT = Path(__file__).resolve().parents[1]
WATCHDOG_MS = 20  # the rig's default
SLACK_MS = 0.2  # the issue: watchdog + one tick; stamps are end of frame, so + the EMCY's wire time (0.135 ms)


def test_kill_9_controller_device_fail_safe(tmp_path, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", str(ROOT))
    chan = ["--channel", f"kill{os.getpid()}"]
    path = tmp_path / "killed.mcap"
    kids: list[Child] = []

    def start(name: str, *args: str) -> Child:
        child = Child(name, rig_argv(*args), tmp_path / f"{name}.log")
        kids.append(child)
        return child.start()

    try:
        start("bus", "bus", "serve", *chan)
        time.sleep(1.5)
        recorder = start("recorder", "record", *chan, "--out", str(path), "--devices", "hydraulic", "--quiet")
        time.sleep(1.5)
        device = start("device", "device", "hydraulic", *chan, "--watchdog-ms", str(WATCHDOG_MS),
                       "--quiet")
        controller = start("controller", "control", "hydraulic", *chan, "--duration", "60",
                           "--quiet")
        time.sleep(2.5)
        assert controller.alive() and device.alive(), controller.tail() + device.tail()
        os.kill(controller.pid, signal.SIGKILL)
        controller.wait(5)
        time.sleep(0.5)
        assert device.alive(), device.tail()  # the device survives its controller
        device.stop()
        recorder.stop()
    finally:
        for child in reversed(kids):
            child.stop()
    proto = load_protocol("hydraulic")
    frames = list(read_messages(path, truncation=Truncation.STOP))
    commands = [m for m in frames if m.arbitration_id == proto.command.frame_id]
    emcy = [m for m in frames if m.arbitration_id == proto.emcy.frame_id
            and int(proto.emcy.decode(bytes(m.data))["FaultCode"]) == FaultCode.WATCHDOG]
    assert len(commands) > 500, "the controller ran before it was killed"
    emcy = [m for m in emcy if m.timestamp > commands[-1].timestamp]
    assert emcy, "the recording shows the watchdog EMCY after the last command"
    latency_ms = (emcy[0].timestamp - commands[-1].timestamp) * 1e3
    print(f"last command -> watchdog EMCY: {latency_ms:.2f} ms (watchdog {WATCHDOG_MS} ms)")
    assert WATCHDOG_MS - 1 <= latency_ms <= WATCHDOG_MS + 1 + SLACK_MS
    status = [proto.status.decode(bytes(m.data)) for m in frames
              if m.arbitration_id == proto.status.frame_id and m.timestamp > emcy[0].timestamp]
    assert status and all(s["FailSafe"] == 1 and s["Enabled"] == 0 for s in status)
