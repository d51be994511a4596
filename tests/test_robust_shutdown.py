"""Ctrl-C and SIGTERM of ``rig run`` at any moment: every process ends, no traceback.

A second signal escalates (SIGTERM, then SIGKILL of every child's process group), so
two SIGINTs 150 ms apart must still leave no child alive, above all no SCHED_FIFO one.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

pytestmark = pytest.mark.realtime

ROOT = Path(__file__).resolve().parents[1]


def start(tmp_path: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT), HILRIG_RUNTIME_DIR=str(tmp_path / "rt"))
    return subprocess.Popen([sys.executable, "-m", "rig.cli.main", "run", "hydraulic", "--duration", "30",
                             "--out", str(tmp_path)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def descendants(proc: subprocess.Popen, seen: dict[int, psutil.Process]) -> None:
    try:
        for p in psutil.Process(proc.pid).children(recursive=True):
            seen.setdefault(p.pid, p)
    except psutil.NoSuchProcess:
        pass


def in_rig_code(proc: subprocess.Popen) -> bool:
    """Whether the interpreter is past its own start-up (site) and in rig's: numpy is mapped.

    A SIGINT before rig's first line meets Python's default handler (a traceback
    from site.py); numpy is imported by ``main`` inside its try, after rig's handler.
    """
    try:
        return any("numpy" in (m.path or "") for m in psutil.Process(proc.pid).memory_maps())
    except psutil.Error:
        return False


def signal_and_watch(proc: subprocess.Popen, at: list[float], sig: int = signal.SIGINT,
                     from_rig_code: bool = False):
    """Send ``sig`` at each of ``at`` seconds after start; note every child seen; wait for the end."""
    seen: dict[int, psutil.Process] = {}
    deadline = time.monotonic() + 30
    while from_rig_code and not in_rig_code(proc) and time.monotonic() < deadline:
        time.sleep(0.005)
    t0 = time.monotonic()
    for when in at:
        while time.monotonic() - t0 < when:
            descendants(proc, seen)
            time.sleep(0.01)  # the moment of the signal is the test's variable, not a readiness wait
        proc.send_signal(sig)
    deadline = time.monotonic() + 60  # a graceful stop of each part takes < 10 s, escalation < 3 s
    while proc.poll() is None and time.monotonic() < deadline:
        descendants(proc, seen)
        time.sleep(0.05)
    try:
        out, err = proc.communicate(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
    return seen, out, err


def assert_none_left(seen: dict[int, psutil.Process]) -> None:
    _gone, alive = psutil.wait_procs(list(seen.values()), timeout=10)
    alive = [p for p in alive if p.status() != psutil.STATUS_ZOMBIE]
    for p in alive:
        p.kill()  # the test's own cleanup of what the rig left
    assert not alive, f"left running: {[(p.pid, p.cmdline()[3:5]) for p in alive]}"


@pytest.mark.parametrize("first", [0.5, 1.5, 3.0, 5.0])
def test_two_sigints_150_ms_apart_leave_no_child(tmp_path, first):
    proc = start(tmp_path)
    seen, out, err = signal_and_watch(proc, [first, first + 0.15])
    assert proc.returncode != 0
    assert "Traceback" not in err, err
    assert_none_left(seen)


def test_sigterm_then_sigint_leave_no_child(tmp_path):
    proc = start(tmp_path)
    seen, _out, err = signal_and_watch(proc, [3.0], signal.SIGTERM)
    assert proc.returncode != 0 and "Traceback" not in err, err
    assert_none_left(seen)


@pytest.mark.parametrize("at", [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8])
def test_ctrl_c_early_never_prints_a_traceback(tmp_path, at):
    proc = start(tmp_path)
    seen, out, err = signal_and_watch(proc, [at], from_rig_code=True)
    assert proc.returncode != 0, (out[-1500:], err[-1500:])  # a Ctrl-C lost: say where it went
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert_none_left(seen)
