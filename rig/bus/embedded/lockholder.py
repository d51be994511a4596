"""Who holds the embedded bus's lock when it stays held: the answer to "why did the bus stop?".

A send holds the lock (``flock`` on the channel's bus file) for microseconds. A member stopped
inside one (SIGSTOP, a debugger's breakpoint; a Ctrl-Z waits, :mod:`rig.bus.embedded.holding`)
or stuck there keeps every other member waiting. Linux lists flock holders in ``/proc/locks``
(``1: FLOCK  ADVISORY  WRITE <pid> <major>:<minor>:<inode> 0 EOF``; a waiter's line has ``->``):
sampled a few times, a holder seen in every sample is stuck. Reading it takes no lock.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable

from rig import procfs

SAMPLES = 5
SAMPLE_GAP_S = 0.002  # five samples over 8 ms: a send's hold is microseconds
STATES = {"R": "running", "S": "sleeping", "D": "in an uninterruptible wait", "T": "stopped",
          "t": "stopped by a debugger", "Z": "a zombie", "X": "dead", "I": "idle"}


def holder_in(text: str, dev: int, ino: int) -> int | None:
    """The pid holding a flock on the file (``dev``, ``ino``), from ``/proc/locks``' text."""
    want = f"{os.major(dev):02x}:{os.minor(dev):02x}:{ino}"
    for line in text.splitlines():
        f = line.split()
        if len(f) >= 6 and f[1] == "FLOCK" and f[5] == want and f[4].isdigit():
            return int(f[4])
    return None


def _proc_locks() -> str:
    try:
        return Path("/proc/locks").read_text()
    except OSError:
        return ""


def process(pid: int) -> tuple[str, str]:
    """``(command name, state letter)`` of ``pid`` from ``/proc/PID/stat`` ("?" where unknown)."""
    got = procfs.stat(pid)
    if got is None:
        return "?", "?"
    comm, fields = got
    return comm, fields[0] if fields else "?"


def stuck_holder(path: Path, read: Callable[[], str] = _proc_locks,
                 sleep: Callable[[float], None] = time.sleep) -> dict | None:
    """``{"pid", "comm", "state", "what"}`` of the process holding ``path``'s flock in every one of
    :data:`SAMPLES` samples over ~8 ms; None when no one holds it (at the first look, the usual
    case: one read of ``/proc/locks``) or the holder changed."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    pid = holder_in(read(), st.st_dev, st.st_ino)
    if pid is None:
        return None
    for _ in range(SAMPLES - 1):
        sleep(SAMPLE_GAP_S)
        if holder_in(read(), st.st_dev, st.st_ino) != pid:
            return None
    comm, state = process(pid)
    return {"pid": pid, "comm": comm, "state": state, "what": STATES.get(state, state)}
