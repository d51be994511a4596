"""The bus lock's priority ceiling (rig.bus.embedded.ceiling): a node on the normal scheduler
waits for and holds the embedded bus's lock at SCHED_FIFO, and goes back to its own policy after.

Each case runs the node in a process of its own, on the normal scheduler, while this test holds
the lock (flock on the channel's bus file): the node sleeps on it, and its policy is read from
outside meanwhile.  ``HILRIG_LOCK_CEILING=0`` is the case that must come out the other way.
"""

from __future__ import annotations

import fcntl
import functools
import os
import subprocess
import sys
from pathlib import Path

import can
import pytest

from conftest import timeout_scale, wait_for
from rig.bus.embedded import ceiling, direct
from rig.bus.embedded.client import EmbeddedBus
from rig.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(not direct.available(), reason="no named pipes here")

NODE = r'''
import os, sys
from rig.lean import keep_mf4_out
keep_mf4_out()  # started as the rig's own processes are: ~0.9 s of CPU less
import can
from rig.bus.embedded.client import EmbeddedBus
timing, action = sys.argv[1:3]
bus = None if action == "join" else EmbeddedBus("t", timing=timing, linger=0.3)
print("ready", flush=True)
sys.stdin.readline()
if action == "join":
    bus = EmbeddedBus("t", timing=timing, linger=0.3)
elif action == "send":
    bus.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
else:  # a receive in bitrate timing syncs: lock, stamp, drain
    bus.recv(0)
print("after", os.sched_getscheduler(0), flush=True)
bus.shutdown()
'''


@functools.cache
def _may_use_fifo() -> bool:
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(%d))" % ceiling.DEFAULT
    return subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0


def _asleep_on_the_lock(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/wchan").read_text().startswith("locks_lock")
    except OSError:
        return False


CEILING = str(ceiling.DEFAULT)


@pytest.mark.realtime
@pytest.mark.parametrize("timing, action, prio", [
    ("ideal", "send", CEILING), ("bitrate", "send", CEILING), ("bitrate", "recv", CEILING),
    ("ideal", "join", CEILING),
    ("ideal", "send", "0"),  # the ceiling off: the case that must come out the other way
])
def test_a_normal_node_waits_for_and_holds_the_lock_at_the_ceiling(rt, per_frame_path, timing, action, prio):
    if prio != "0" and not _may_use_fifo():
        pytest.skip("this process may not use SCHED_FIFO: the ceiling leaves it as it is")
    first = EmbeddedBus("t", timing=timing, linger=0.3)  # the channel and its server, up
    node = subprocess.Popen([sys.executable, "-c", NODE, timing, action], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONPATH=str(ROOT), **{ceiling.CEILING_ENV: prio}))
    try:
        assert node.stdout.readline() == "ready\n", node.stderr.read()
        assert os.sched_getscheduler(node.pid) == os.SCHED_OTHER
        fd = os.open(direct.bus_file("t"), os.O_RDWR)
        fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            node.stdin.write("go\n")
            node.stdin.flush()
            wait_for(lambda: _asleep_on_the_lock(node.pid), "the node asleep on the bus lock", 30,
                     watch=[node], poll=0.01)
            policy, held_at = os.sched_getscheduler(node.pid), os.sched_getparam(node.pid).sched_priority
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
        out, err = node.communicate(timeout=30 * timeout_scale())
    finally:
        if node.poll() is None:
            node.kill()
            node.wait()
        first.shutdown()
    assert node.returncode == 0, err
    if prio == "0":  # no ceiling: it waits, and would hold the lock, on the fair scheduler
        assert (policy, held_at) == (os.SCHED_OTHER, 0)
    else:
        assert (policy, held_at) == (os.SCHED_FIFO, ceiling.DEFAULT)
    assert out.splitlines()[-1] == f"after {os.SCHED_OTHER}"  # its own policy again once it let go


NOBODY = 65534


@pytest.mark.realtime
def test_a_node_that_may_not_use_fifo_sends_as_before(rt, per_frame_path):
    """Another user (no CAP_SYS_NICE): SCHED_FIFO is refused, and the frames go out unboosted."""
    if os.getuid() != 0:
        pytest.skip("needs root, to become another user")
    first = EmbeddedBus("t", timing="ideal", linger=0.3)
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: no pytest, no exceptions out of here
        code = 1
        try:
            os.close(r)
            bus = EmbeddedBus("t", timing="ideal", linger=0.3)
            # joined, and the members' FIFOs opened by a first send, then the privileges go
            bus.send(can.Message(arbitration_id=0x0FF, data=b"\x01", is_extended_id=False))
            os.setgroups([])
            os.setgid(NOBODY)
            os.setuid(NOBODY)
            for k in range(3):
                bus.send(can.Message(arbitration_id=0x100 + k, data=b"\x01", is_extended_id=False))
            os.write(w, f"{os.sched_getscheduler(0)}\n".encode())
            code = 0
        except BaseException as exc:  # reported to the test through the pipe
            os.write(w, f"error {exc!r}\n".encode())
        os._exit(code)
    os.close(w)
    with os.fdopen(r) as lines:
        line = lines.readline()
    os.waitpid(pid, 0)
    try:
        got = [first.recv(10 * timeout_scale()) for _ in range(4)]
    finally:
        first.shutdown()
    assert line == f"{os.SCHED_OTHER}\n"
    assert [m.arbitration_id for m in got if m is not None] == [0x0FF, 0x100, 0x101, 0x102]


def test_a_real_time_thread_keeps_its_priority():
    if not _may_use_fifo():
        pytest.skip("this process may not use SCHED_FIFO")
    probe = ("import os\nfrom rig.bus.embedded import ceiling\n"
             "os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(59))\n"
             "with ceiling.boosted() as raised:\n"
             "    print(raised, os.sched_getparam(0).sched_priority)\n")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert out.stdout.split() == ["False", "59"], out.stderr


@pytest.mark.parametrize("raw, why", [("x", "not an integer"), ("100", "outside 0-99"), ("-1", "outside 0-99")])
def test_a_bad_ceiling_setting_is_refused_by_name(monkeypatch, raw, why):
    monkeypatch.setenv(ceiling.CEILING_ENV, raw)
    with pytest.raises(ConfigError, match=f"{ceiling.CEILING_ENV}.*{why}"):
        ceiling.priority()


def test_the_ceiling_is_above_every_loop_of_the_rig(monkeypatch):
    import argparse
    from rig.cli import bus, common, control, device, sync
    from rig.realtime.conductor import RECORDER_PRIORITY
    seen: list[int] = []
    real = common.add_realtime_flags

    def add_realtime_flags(parser, default_priority: int) -> None:
        seen.append(default_priority)
        real(parser, default_priority)
    monkeypatch.setattr(common, "add_realtime_flags", add_realtime_flags)  # bus.py imports it late
    for mod in (bus, control, device, sync):
        mod.add_parser(argparse.ArgumentParser().add_subparsers())
    assert len(seen) == 4 and max(seen + [RECORDER_PRIORITY]) < ceiling.DEFAULT, seen


PROCESS_STATE = r'''
import argparse, os
from rig.bus.embedded import ceiling
from rig.cli.common import apply_realtime_from_args
from rig.realtime.sched import apply_realtime, leave_fifo
report = apply_realtime(priority=10, lock_memory=False, freeze_gc=False)
print(bool(report.fifo_priority), ceiling._realtime)
leave_fifo(report)
print(ceiling._realtime, ceiling.current())
args = argparse.Namespace(realtime="off", priority=59, cpu=None, cpu_latency=None)
apply_realtime_from_args(args, print)
print(ceiling.current())
with ceiling.boosted() as raised:
    print(raised)
'''


def test_the_rigs_loops_declare_themselves_and_realtime_off_turns_it_off():
    """A loop at SCHED_FIFO skips even the check (declared by apply_realtime, undone by
    leave_fifo); ``--realtime off`` takes no SCHED_FIFO at all, the lock's ceiling included."""
    if not _may_use_fifo():
        pytest.skip("this process may not use SCHED_FIFO")
    out = subprocess.run([sys.executable, "-c", PROCESS_STATE], capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert out.stdout.splitlines() == ["True True", f"False {ceiling.DEFAULT}", "0", "False"], out.stderr
