"""A node stopped from its terminal (SIGTSTP, Ctrl-Z) never holds the bus lock while stopped."""

from __future__ import annotations

import errno
import fcntl
import os
import signal
import subprocess
import sys
import time

import pytest

from rig.bus.embedded import ceiling, direct, holding, lockholder, wire

from conftest import ROOT, timeout_scale

fast = pytest.importorskip("rig.bus.embedded._fast", reason="the deferral is the C path's (not built)")

# sends as fast as it can to many members (the writes to their FIFOs are under the lock), so
# that a stop at a random moment finds it holding the lock most of the time: 37 of 40 stops
# here with SIGTSTP's default action. It runs without the lock's priority ceiling, as another
# user's process (no SCHED_FIFO) or a real-time loop does; at the ceiling a stop from a normal
# process rarely lands inside (0-1 of 40 SIGTSTP, 1-18 of 40 SIGSTOP here).
SENDER = r'''
import signal, sys
import can
from rig.bus.embedded.client import EmbeddedBus
bus = EmbeddedBus(sys.argv[1], timing=sys.argv[2], linger=0.3)
members = [EmbeddedBus(sys.argv[1], timing=sys.argv[2], linger=0.3) for _ in range(24)]  # never read
if sys.argv[3] == "default":  # the must-fail case: SIGTSTP's default action again
    signal.signal(signal.SIGTSTP, signal.SIG_DFL)
msg = can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False)
print("ready", flush=True)
while True:
    bus.send(msg)
'''
STOPS = 40


def _state(pid: int) -> str:
    return lockholder.process(pid)[1]


def _wait_state(pid: int, want: bool) -> None:
    deadline = time.monotonic() + 10 * timeout_scale()
    while (_state(pid) in "Tt") != want:
        assert time.monotonic() < deadline, f"pid {pid} state {_state(pid)}"
        time.sleep(0.001)


def _lock_is_held(fd: int) -> bool:
    """Held for 20 ms on end (the bus server's own brief holds aside)."""
    for _ in range(10):
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            assert exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN)
            time.sleep(0.002)
            continue
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    return True


def _stops_holding(tmp_path, timing: str, mode: str) -> int:
    """How many of STOPS terminal stops of a busy sender left the bus lock held."""
    script = tmp_path / "sender.py"
    script.write_text(SENDER)
    # a process group of its own whose parent (this test) is in the session: SIGTSTP's default
    # stops it, as a shell's job (an orphaned group, pytest's own under nohup, ignores SIGTSTP)
    proc = subprocess.Popen([sys.executable, str(script), "h", timing, mode], stdout=subprocess.PIPE,
                            text=True, env=dict(os.environ, PYTHONPATH=str(ROOT),
                                                **{ceiling.CEILING_ENV: "0"}), process_group=0)
    fd = -1
    try:
        assert proc.stdout.readline() == "ready\n"  # type: ignore[union-attr]
        fd = wire.open_private(direct.bus_file("h"), os.O_RDWR)
        held = 0
        for _ in range(STOPS):
            os.kill(proc.pid, signal.SIGTSTP)
            _wait_state(proc.pid, True)
            held += _lock_is_held(fd)
            os.kill(proc.pid, signal.SIGCONT)
            _wait_state(proc.pid, False)
            time.sleep(0.002)
        return held
    finally:
        if fd >= 0:
            os.close(fd)
        proc.kill()
        proc.wait(10)


@pytest.mark.parametrize("timing", ["ideal", "bitrate"])
def test_a_terminal_stop_waits_until_the_lock_is_let_go(rt, tmp_path, timing):
    assert _stops_holding(tmp_path, timing, "deferred") == 0


def test_without_the_deferral_some_stops_hold_the_lock(rt, tmp_path):
    """The must-fail case: SIGTSTP's default stops the sender inside its sends too."""
    assert _stops_holding(tmp_path, "ideal", "default") >= STOPS // 4


def test_an_orphaned_process_group_is_not_stopped_as_by_the_default(rt, tmp_path):
    """The deferred stop is SIGTSTP's default action again, so a group with no parent in its
    session to continue it (here a session of its own) ignores it, as the kernel's default does."""
    script = tmp_path / "sender.py"
    script.write_text(SENDER)
    proc = subprocess.Popen([sys.executable, str(script), "h", "ideal", "deferred"], stdout=subprocess.PIPE,
                            text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)), start_new_session=True)
    try:
        assert proc.stdout.readline() == "ready\n"  # type: ignore[union-attr]
        os.kill(proc.pid, signal.SIGTSTP)
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            assert _state(proc.pid) not in "Tt"
            time.sleep(0.01)
    finally:
        proc.kill()
        proc.wait(10)


def test_a_programs_own_sigtstp_handler_is_kept():
    def mine(signum, frame):  # pragma: no cover - never delivered
        pass
    before = signal.signal(signal.SIGTSTP, mine)
    try:
        assert holding.defer(fast) is False
        assert signal.getsignal(signal.SIGTSTP) is mine
    finally:
        signal.signal(signal.SIGTSTP, before)


def test_no_c_path_no_deferral():
    assert holding.defer(None) is False
