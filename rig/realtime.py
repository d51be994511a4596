"""Real-time settings for a rig process: SCHED_FIFO, CPU affinity, locked memory, GC.

Each is asked for where the OS permits it; what was granted is reported once,
so a user knows what the timing figures stand on.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
from dataclasses import dataclass, field

_MCL_CURRENT, _MCL_FUTURE = 1, 2
_PR_SET_TIMERSLACK = 29


@dataclass
class RealtimeReport:
    """What a process asked for and what it got."""

    fifo_priority: int | None = None
    affinity: tuple[int, ...] | None = None
    memory_locked: bool = False
    gc_frozen: bool = False
    timer_slack_ns: int | None = None
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        parts = [f"SCHED_FIFO {self.fifo_priority}" if self.fifo_priority else "SCHED_OTHER",
                 f"CPUs {','.join(map(str, self.affinity))}" if self.affinity else "any CPU",
                 "memory locked" if self.memory_locked else "memory not locked",
                 "GC frozen" if self.gc_frozen else "GC on"]
        if self.timer_slack_ns is not None:
            parts.append(f"timer slack {self.timer_slack_ns} ns")
        text = ", ".join(parts)
        return text + (f" ({'; '.join(self.notes)})" if self.notes else "")


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name, use_errno=True) if name else None
    except OSError:
        return None


def apply_realtime(priority: int | None = 50, cpus: tuple[int, ...] | None = None,
                   lock_memory: bool = True, freeze_gc: bool = True) -> RealtimeReport:
    """Ask for real-time scheduling; never fail, report what was granted.

    ``priority=None`` keeps the normal scheduler.  A SCHED_FIFO process that
    sleeps between ticks costs the others nothing; one that spun would starve
    them on a 2-core machine, so the rig's loops only ever sleep.
    """
    report = RealtimeReport()
    libc = _libc()
    if libc is not None and hasattr(libc, "prctl"):
        # Linux rounds sleeps up by the timer slack (50 us by default): ask for 1 us.
        if libc.prctl(_PR_SET_TIMERSLACK, 1000, 0, 0, 0) == 0:
            report.timer_slack_ns = 1000
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            report.fifo_priority = priority
        except (OSError, AttributeError) as exc:
            report.notes.append(f"SCHED_FIFO not permitted: {exc}")
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
            report.affinity = tuple(sorted(os.sched_getaffinity(0)))
        except (OSError, AttributeError) as exc:
            report.notes.append(f"CPU affinity not permitted: {exc}")
    if lock_memory and libc is not None:
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            report.memory_locked = True
        else:
            report.notes.append(f"mlockall failed: {os.strerror(ctypes.get_errno())}")
    if freeze_gc:
        gc.collect()
        gc.freeze()  # objects alive now are never scanned again
        gc.disable()  # no collection pauses during the run; cycles are avoided on the hot path
        report.gc_frozen = True
    return report


def release_realtime(report: RealtimeReport) -> None:
    """Undo the GC part (scheduling ends with the process)."""
    if report.gc_frozen:
        gc.enable()
        gc.unfreeze()
