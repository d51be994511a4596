"""`rig bus stats` names a member that holds the bus lock on end (stopped inside a send)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from rig.bus.embedded import direct, lockholder
from rig.bus.embedded.client import EmbeddedBus

from conftest import ROOT, timeout_scale

LOCKS = """1: FLOCK  ADVISORY  WRITE 4242 fe:00:2155093 0 EOF
1: -> FLOCK  ADVISORY  WRITE 4343 fe:00:2155093 0 EOF
2: POSIX  ADVISORY  WRITE 99 fe:00:777 0 EOF
"""
DEV = os.makedev(0xFE, 0)


def test_the_holder_is_read_from_proc_locks_and_not_a_waiter():
    assert lockholder.holder_in(LOCKS, DEV, 2155093) == 4242
    assert lockholder.holder_in(LOCKS, DEV, 777) is None  # a POSIX lock, not a flock
    assert lockholder.holder_in(LOCKS, DEV, 1) is None
    assert lockholder.holder_in("garbage\n1: FLOCK x\n", DEV, 2155093) is None


def test_a_holder_that_changes_between_samples_is_no_stuck_holder(tmp_path):
    path = tmp_path / "f.bus"
    path.write_bytes(b"")
    st = os.stat(path)
    line = "1: FLOCK  ADVISORY  WRITE {} {:02x}:{:02x}:{} 0 EOF\n"
    seen = iter([line.format(10, os.major(st.st_dev), os.minor(st.st_dev), st.st_ino)] * 3
                + [line.format(11, os.major(st.st_dev), os.minor(st.st_dev), st.st_ino)] * 2)
    assert lockholder.stuck_holder(path, read=lambda: next(seen), sleep=lambda s: None) is None
    steady = line.format(os.getpid(), os.major(st.st_dev), os.minor(st.st_dev), st.st_ino)
    got = lockholder.stuck_holder(path, read=lambda: steady, sleep=lambda s: None)
    assert got is not None and got["pid"] == os.getpid() and got["state"] in "RS"
    assert lockholder.stuck_holder(path, read=lambda: "", sleep=lambda s: None) is None


HOLD = r'''
import fcntl, os, signal, sys
fd = os.open(sys.argv[1], os.O_RDWR)
fcntl.flock(fd, fcntl.LOCK_EX)
print("held", flush=True)
os.kill(os.getpid(), signal.SIGSTOP)  # as a member stopped inside a send
'''


def _stats(env: dict[str, str]) -> str:
    out = subprocess.run([sys.executable, "-m", "rig.cli.main", "bus", "stats", "--channel", "t"],
                         capture_output=True, text=True, env=env, timeout=60 * timeout_scale())
    assert out.returncode == 0, out.stderr
    return out.stdout


@pytest.mark.skipif(not os.path.exists("/proc/locks"), reason="no /proc/locks here")
def test_rig_bus_stats_names_a_member_stopped_holding_the_lock(rt):
    bus = EmbeddedBus("t", timing="ideal", linger=0.3)  # node to node: its server counts aside
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(direct.bus_file("t"))],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "held\n"  # type: ignore[union-attr]
        said = _stats(env)
        assert (f"lock      held by pid {holder.pid} (python" in said and "stopped (T)" in said
                and f"kill -CONT {holder.pid}" in said), said
    finally:
        holder.kill()
        holder.wait(10)
    try:
        said = _stats(env)  # the must-fail case: a lock no one holds is not reported
        assert "lock " not in said and "held by" not in said, said
    finally:
        bus.shutdown()
