"""The 1 kHz tick clock: absolute deadlines, sleeping to each, measuring lateness.

Deadlines are ``t0 + k * period`` on ``time.perf_counter_ns`` (CLOCK_MONOTONIC,
shared by every process on the host), so lateness never accumulates.  The
clock sleeps to each deadline; it spins through the last ``spin_ns`` only if
asked, because on a 2-core machine shared with the rest of the rig spinning
takes the CPU the other processes need (measured: it made lateness worse).

Every wake-up costs a latency (the kernel's, then the interpreter's: here
20-40 us) before the tick can begin.  Like KVM's ``lapic_timer_advance``,
the clock programs its wake-up earlier by the least such latency it measured
over the last :data:`ADVANCE_WINDOW` ticks (at most :data:`ADVANCE_MAX_NS`),
so ticks begin at their deadline rather than a constant time after it; a
wake-up quicker than that least one begins its tick a little early (counted
as ``early``; lateness is then negative).  ``wake_advance=False`` turns it off.

The clock does not own the loop: a node asks :meth:`remaining_s` and blocks in
its own I/O call (``bus.recv(timeout)``) until the next deadline, so it
receives frames while it waits and never polls.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

from rig.metrics import StatsRing, percentiles_us


ADVANCE_WINDOW = 256  # ticks over which the least wake-up latency is taken
ADVANCE_MAX_NS = 100_000


@dataclass(frozen=True)
class TimingStats:
    """Lateness and work per tick, in microseconds."""

    ticks: int
    late_p50_us: float
    late_p99_us: float
    late_p999_us: float
    late_max_us: float
    work_p50_us: float
    work_p99_us: float
    overruns: int  # ticks started a whole period or more late
    early: int = 0  # ticks begun before their deadline (a quicker wake-up than the advance)
    advance_us: float = 0.0  # the wake-up advance at the end

    def as_dict(self) -> dict[str, float]:
        return dict(self.__dict__)


class TickClock:
    """Absolute-deadline periodic clock.

    Usage::

        clock = TickClock(1_000_000)
        clock.start()
        while running:
            wait = clock.remaining_s()
            if wait > 0:
                handle(bus.recv(timeout=wait))   # or clock.sleep()
                continue
            k = clock.begin_tick()
            ... work ...
            clock.end_tick()
    """

    def __init__(self, period_ns: int = 1_000_000, *, spin_ns: int = 0,
                 wake_advance: bool = True,
                 now: Callable[[], int] = time.perf_counter_ns) -> None:
        if period_ns <= 0:
            raise ValueError(f"period must be positive, got {period_ns} ns")
        self.period_ns = period_ns
        self.spin_ns = spin_ns
        self.wake_advance = wake_advance and not spin_ns  # a spin already lands on time
        self.advance_ns = 0
        self.early = 0
        self._least: int | None = None  # least wake-up latency in this window
        self._seen = 0
        self._now = now
        self.t0_ns = 0
        self.k = 0
        self.overruns = 0
        self.overrun = False  # whether the tick begun last started a whole period or more late
        self._tick_start = 0
        self.lateness = StatsRing()
        self.work = StatsRing()

    def start(self, t0_ns: int | None = None) -> None:
        """Set tick 0's deadline (default: one period from now)."""
        self.t0_ns = (self._now() + self.period_ns) if t0_ns is None else t0_ns
        self.k = 0

    def now_ns(self) -> int:
        """The clock's time (ns)."""
        return self._now()

    @property
    def deadline_ns(self) -> int:
        return self.t0_ns + self.k * self.period_ns

    def remaining_s(self) -> float:
        """Seconds until the next wake-up (the deadline less the advance); 0.0 when due."""
        rem = self.deadline_ns - self.advance_ns - self._now()
        if rem <= self.spin_ns:
            return 0.0
        return (rem - self.spin_ns) / 1e9

    def sleep(self) -> None:
        """Sleep to the next deadline (then spin ``spin_ns`` if configured)."""
        rem = self.remaining_s()
        if rem > 0:
            time.sleep(rem)
        while self.spin_ns and self._now() < self.deadline_ns:
            pass  # only with a core of its own: see the module docstring

    def begin_tick(self) -> int:
        """Mark the start of the due tick; return its index."""
        now = self._now()
        late = now - self.deadline_ns
        self.lateness.add(late)
        self.overrun = late >= self.period_ns
        if self.overrun:
            self.overruns += 1
        elif late < 0:
            self.early += 1
        if self.wake_advance:
            woke = late + self.advance_ns  # from the programmed wake-up to now
            if self._least is None or woke < self._least:
                self._least = woke
            self._seen += 1
            if self._seen >= ADVANCE_WINDOW:
                self.advance_ns = max(0, min(self._least, ADVANCE_MAX_NS))
                self._least, self._seen = None, 0
        self._tick_start = now
        return self.k

    def end_tick(self) -> None:
        self.work.add(self._now() - self._tick_start)
        self.k += 1

    def skip_missed(self) -> int:
        """Move past the deadlines already gone (a late wake-up); return how many were skipped.

        For a node whose ticks must not come in a burst to catch up (the SYNC producer).
        """
        behind = (self._now() - self.deadline_ns) // self.period_ns
        if behind < 0:
            return 0
        self.k += behind + 1
        return behind + 1

    def stats(self) -> TimingStats:
        late = self.lateness.values_us()
        work = self.work.values_us()
        p50, p99, p999, pmax = percentiles_us(late, (50, 99, 99.9, 100))
        w50, w99 = percentiles_us(work, (50, 99))
        return TimingStats(ticks=len(self.lateness), late_p50_us=p50, late_p99_us=p99,
                           late_p999_us=p999, late_max_us=pmax, work_p50_us=w50,
                           work_p99_us=w99, overruns=self.overruns, early=self.early,
                           advance_us=self.advance_ns / 1000.0)
