"""CPU of the rig's processes, read from ``/proc/<pid>/stat`` while they run (no extra process)."""

from __future__ import annotations

import os
import time
from typing import Iterable

from rig import procfs

_CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a process from /proc/<pid>/stat (None once it is gone)."""
    got = procfs.stat(pid)
    if got is None:
        return None
    fields = got[1]  # from the state on: utime and stime are the 12th and 13th
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK


class CpuMeter:
    """Each process's CPU in % of one core, from ``settle_s`` after the meter starts (past the
    imports and start-up) to its last sample while alive; the caller samples (the conductor's
    watch ticks, every 0.2 s)."""

    def __init__(self, settle_s: float) -> None:
        self.start = time.monotonic() + settle_s
        self.first: dict[str, tuple[float, float]] = {}
        self.last: dict[str, tuple[float, float]] = {}

    def sample(self, processes: Iterable[tuple[str, int]]) -> None:
        """Sample ``(name, pid)`` of the processes alive (a reaped PID may be anyone's: skip it)."""
        now = time.monotonic()
        if now < self.start:
            return
        for name, pid in processes:
            cpu = cpu_seconds(pid)
            if cpu is None:
                continue
            self.first.setdefault(name, (now, cpu))
            self.last[name] = (now, cpu)

    def percent(self, min_span_s: float = 0.5) -> dict[str, float]:
        """Name -> % of one core, for processes sampled over at least ``min_span_s``."""
        out: dict[str, float] = {}
        for name, (t0, c0) in self.first.items():
            t1, c1 = self.last[name]
            if t1 - t0 >= min_span_s:
                out[name] = 100 * (c1 - c0) / (t1 - t0)
        return out
