"""Real-time settings for a rig process: SCHED_FIFO, CPU affinity, locked memory, GC.

Each is asked for where the OS permits it; what was granted is reported once,
so a user knows what the timing figures stand on.

One more is only asked for on request: a CPU wake-up latency target
(``cpu_latency_us``, Linux's PM QoS ``/dev/cpu_dma_latency``, held while the
process lives).  ``cyclictest`` sets it to 0 us by default; then idle CPUs do
not halt but poll in the kernel's idle loop, so a timer wakes its task at once.
On this VM that is the difference between a sleeping loop's p99 lateness of
about 45 us and several hundred (measured: ``bench/bench_clock.py``), but an
idle CPU that polls is a CPU the host sees busy, so the rig leaves it off
unless asked (``--cpu-latency 0``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import struct
import sys
from dataclasses import dataclass, field

_MCL_CURRENT, _MCL_FUTURE = 1, 2
_PR_SET_TIMERSLACK = 29
_PR_SET_THP_DISABLE = 41
PM_QOS_DEVICE = "/dev/cpu_dma_latency"


@dataclass
class RealtimeReport:
    """What a process asked for and what it got."""

    fifo_priority: int | None = None
    affinity: tuple[int, ...] | None = None
    memory_locked: bool = False
    gc_frozen: bool = False
    timer_slack_ns: int | None = None
    cpu_latency_us: int | None = None
    huge_pages_off: bool = False
    notes: list[str] = field(default_factory=list)
    _pm_qos_fd: int = field(default=-1, repr=False, compare=False)

    def summary(self) -> str:
        parts = [f"SCHED_FIFO {self.fifo_priority}" if self.fifo_priority else "SCHED_OTHER",
                 f"CPUs {','.join(map(str, self.affinity))}" if self.affinity else "any CPU",
                 "memory locked" if self.memory_locked else "memory not locked",
                 "GC frozen" if self.gc_frozen else "GC on"]
        if self.timer_slack_ns is not None:
            parts.append(f"timer slack {self.timer_slack_ns} ns")
        if self.cpu_latency_us is not None:
            parts.append(f"CPU latency target {self.cpu_latency_us} us")
        if self.huge_pages_off:
            parts.append("no transparent huge pages")
        text = ", ".join(parts)
        return text + (f" ({'; '.join(self.notes)})" if self.notes else "")


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name, use_errno=True) if name else None
    except OSError:
        return None


def _request_cpu_latency(report: RealtimeReport, latency_us: int) -> None:
    """Hold a PM QoS request: no CPU idle state slower to leave than ``latency_us``."""
    try:
        fd = os.open(PM_QOS_DEVICE, os.O_WRONLY)
    except OSError as exc:
        report.notes.append(f"CPU latency target not permitted: {exc}")
        return
    try:
        os.write(fd, struct.pack("=i", latency_us))  # the kernel's ABI: a native s32
    except OSError as exc:
        os.close(fd)
        report.notes.append(f"CPU latency target refused: {exc}")
        return
    report.cpu_latency_us, report._pm_qos_fd = latency_us, fd  # closing it ends the request


def apply_realtime(priority: int | None = 50, cpus: tuple[int, ...] | None = None,
                   lock_memory: bool = True, freeze_gc: bool = True,
                   cpu_latency_us: int | None = None) -> RealtimeReport:
    """Ask for real-time scheduling; never fail, report what was granted.

    ``priority=None`` keeps the normal scheduler.  A SCHED_FIFO process that
    sleeps between ticks costs the others nothing; one that spun would starve
    them on a 2-core machine, so the rig's loops only ever sleep.
    ``cpu_latency_us``: also hold a CPU wake-up latency target (see the module
    docstring; None: none).
    """
    if cpu_latency_us is not None and cpu_latency_us < 0:
        raise ValueError(f"CPU latency target must be >= 0 us, got {cpu_latency_us}")
    report = RealtimeReport()
    libc = _libc()
    prctl = getattr(libc, "prctl", None)
    # Linux rounds sleeps up by the timer slack (50 us by default): ask for 1 us.
    if prctl is not None and prctl(_PR_SET_TIMERSLACK, 1000, 0, 0, 0) == 0:
        report.timer_slack_ns = 1000
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
            report.affinity = tuple(sorted(os.sched_getaffinity(0)))
        except (OSError, AttributeError) as exc:
            report.notes.append(f"CPU affinity not permitted: {exc}")
    if lock_memory and libc is not None:
        # khugepaged collapsing this process's pages (numpy asks for huge pages for its big
        # arrays) holds a page-table lock for 0.3-1 ms on whichever CPU it runs: a SCHED_FIFO
        # loop woken there waits it out (kernel traces in docs/benchmarks.md); a locked,
        # preallocated process gains nothing from huge pages anyway
        if prctl is not None and prctl(_PR_SET_THP_DISABLE, 1, 0, 0, 0) == 0:
            report.huge_pages_off = True
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            report.memory_locked = True
        else:
            report.notes.append(f"mlockall failed: {os.strerror(ctypes.get_errno())}")
    if cpu_latency_us is not None:
        _request_cpu_latency(report, cpu_latency_us)
    if freeze_gc:
        gc.collect()
        gc.freeze()  # objects alive now are never scanned again
        gc.disable()  # no collection pauses during the run; cycles are avoided on the hot path
        report.gc_frozen = True
    # last: locking every page in and the collection take tens of ms in a big process; done at
    # SCHED_FIFO they would hold a CPU from the loops already running (another board's, say)
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            report.fifo_priority = priority
            _tell_bus_ceiling(True)  # its sends need no boost, nor the check for one
        except (OSError, AttributeError) as exc:
            report.notes.append(f"SCHED_FIFO not permitted: {exc}")
    return report


def _tell_bus_ceiling(realtime: bool) -> None:
    """Tell the embedded bus's lock ceiling (rig.bus.embedded.ceiling) whether this process runs
    real-time; only where it uses that bus (the module is loaded: the rig's loops open their bus
    first), since importing it would load python-can into a process that has no bus."""
    ceiling = sys.modules.get("rig.bus.embedded.ceiling")
    if ceiling is not None:
        ceiling.declare_realtime(realtime)


def leave_fifo(report: RealtimeReport | None) -> None:
    """Back to SCHED_OTHER once the loop is over: the report's work (percentiles, indices, files)
    must not hold a CPU from the loops still running, another board's on a shared bus."""
    if report is None or not report.fifo_priority:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        _tell_bus_ceiling(False)  # its bus's leave, after the loop, holds the lock boosted again
    except OSError:
        pass


def release_realtime(report: RealtimeReport) -> None:
    """Undo the GC part and end the latency request (scheduling ends with the process)."""
    if report.gc_frozen:
        gc.enable()
        gc.unfreeze()
        report.gc_frozen = False
    if report._pm_qos_fd >= 0:
        os.close(report._pm_qos_fd)
        report._pm_qos_fd, report.cpu_latency_us = -1, None
