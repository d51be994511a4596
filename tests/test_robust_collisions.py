"""Two runs that would share a file or a bus; the run folder left behind.

Recording names cannot collide (time, PID, a number) and are created exclusively;
a run on a channel another bus server already serves is refused before any of its
nodes joins; the run folder goes when the run is ok and is named when it is kept.
"""

from __future__ import annotations

import os
import time

import pytest

from rig.bus.embedded.client import stats
from rig.cli.run import _recording_path
from rig.errors import BusError, ConfigError
from rig.realtime.conductor import Rig
from rig.realtime.processes import Child, rig_argv
from robust_helpers import settings


def test_runs_in_the_same_second_get_their_own_files(tmp_path):
    a = _recording_path(tmp_path, "hydraulic-bc-td-test2")
    b = _recording_path(tmp_path, "hydraulic-bc-td-test2")
    assert a != b and a.exists() and b.exists()  # both reserved, created with O_EXCL
    assert str(os.getpid()) in a.name


def test_an_explicit_recording_that_exists_is_refused(tmp_path):
    path = tmp_path / "mine.mcap"
    assert _recording_path(path, "hydraulic-bc-td-test2") == path
    with pytest.raises(ConfigError, match="exists"):
        _recording_path(path, "hydraulic-bc-td-test2")


def test_a_run_on_a_busy_channel_is_refused_before_its_nodes_join(tmp_path, monkeypatch):
    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(tmp_path / "rt"))
    channel = f"busy{os.getpid()}"
    server = Child("bus", rig_argv("bus", "serve", "--channel", channel), tmp_path / "bus.log").start()
    try:
        deadline = time.monotonic() + 30
        while True:  # ready when it answers
            try:
                before = stats(channel, timeout=1.0)
                break
            except BusError:
                assert server.alive() and time.monotonic() < deadline, server.tail()
                time.sleep(0.1)
        rig = Rig(settings(tmp_path, 2.0, bus_flags=("--channel", channel)))
        t0 = time.monotonic()
        outcome = rig.run()
        took = time.monotonic() - t0
        after = stats(channel, timeout=1.0)
    finally:
        server.stop()
    assert not outcome.ok and "in use" in outcome.problems[0], outcome.problems
    assert took < 10.0  # refused at once: no process of the run was started (each takes > 0.2 s)
    assert rig.children == [] and after["nodes"] == before["nodes"] and after["frames"] == before["frames"]
    assert any(str(rig.tmp) in p for p in outcome.problems) and rig.tmp.is_dir()  # kept, and said where


@pytest.mark.realtime
def test_an_ok_run_removes_its_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(tmp_path / "rt"))
    rig = Rig(settings(tmp_path, 1.0))
    outcome = rig.run()
    assert outcome.ok, outcome.problems
    assert not rig.tmp.exists()
