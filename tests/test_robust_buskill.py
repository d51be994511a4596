"""kill -9 of the bus server mid-run: every node exits, the run blames the server, on record."""

from __future__ import annotations

import os
import signal

import pytest

from rig.recording.reader import Truncation, iter_recorded
from rig.recording.topics import EVENTS_TOPIC
from robust_helpers import RigThread, settings

pytestmark = pytest.mark.realtime


def test_killed_bus_server_is_blamed_and_recorded(tmp_path, monkeypatch):
    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(tmp_path / "rt"))
    run = RigThread(settings(tmp_path, 30.0)).start()
    try:
        run.wait_commands(500)
        bus = run.child("bus")
        os.kill(bus.pid, signal.SIGKILL)
    finally:
        outcome = run.join()
    assert not outcome.ok
    first = outcome.problems[0]
    assert first.startswith(f"bus server (pid {bus.pid}) died: killed by SIGKILL"), outcome.problems
    assert all(not c.alive() for c in run.rig.children)
    events = [r.decode() for r in iter_recorded(outcome.settings.path, topics=(EVENTS_TOPIC,),
                                                truncation=Truncation.STOP)]
    faults = [e for e in events if e.kind == "fault"]
    assert faults and any("bus" in e.text for e in faults), [(e.kind, e.text) for e in events]
