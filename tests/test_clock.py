"""TickClock with an injected fake ``now``: deadlines, lateness, overruns, spin (no real timing)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rig.realtime import clock as clock_mod
from rig.realtime.clock import TickClock
from rig.metrics import StatsRing

MS = 1_000_000


class FakeTime:
    """A settable ``perf_counter_ns``; ``sleep`` advances it instead of sleeping."""

    def __init__(self, t: int = 10 * MS) -> None:
        self.t = t
        self.reads = 0
        self.sleeps: list[float] = []

    def now(self) -> int:
        self.reads += 1
        return self.t

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.t += round(seconds * 1e9)


@pytest.fixture
def fake(monkeypatch: pytest.MonkeyPatch) -> FakeTime:
    f = FakeTime()
    monkeypatch.setattr(clock_mod.time, "sleep", f.sleep)
    return f


def run_ticks(c: TickClock, f: FakeTime, work_ns: list[int], delays_ns: list[int]) -> None:
    """Sleep to each tick, then wake ``delay`` late and spend ``work`` in it."""
    for work, delay in zip(work_ns, delays_ns):
        c.sleep()
        f.t += delay
        c.begin_tick()
        f.t += work
        c.end_tick()


def test_rejects_a_non_positive_period() -> None:
    with pytest.raises(ValueError, match="-5 ns"):
        TickClock(-5)


@pytest.mark.parametrize("t0", [None, 123 * MS])
def test_start_sets_tick_zero_deadline(fake: FakeTime, t0: int | None) -> None:
    c = TickClock(MS, now=fake.now)
    c.start(t0)
    assert c.deadline_ns == (fake.t + MS if t0 is None else t0)
    assert c.k == 0


@pytest.mark.parametrize("period", [MS, 250_000, 2 * MS])
def test_deadlines_are_absolute_whatever_the_work_and_lateness(fake: FakeTime, period: int) -> None:
    c = TickClock(period, now=fake.now)
    c.start()
    t0 = c.t0_ns
    work = [period // 10, period // 2, 3 * period // 4, period // 5]
    late = [0, period // 3, 7_000, 0]
    run_ticks(c, fake, work, late)
    # deadline of tick k is t0 + k * period: lateness and work never shift it
    assert c.deadline_ns == t0 + 4 * period
    assert c.lateness.values_us().tolist() == [d / 1000 for d in late]
    assert c.work.values_us().tolist() == [w / 1000 for w in work]


def test_sleep_sleeps_exactly_to_the_deadline(fake: FakeTime) -> None:
    c = TickClock(MS, now=fake.now)
    c.start()
    fake.t += 300_000  # 0.3 ms spent before the first sleep
    c.sleep()
    assert fake.sleeps == [pytest.approx(0.0007)]
    assert fake.t == c.deadline_ns


def test_remaining_is_zero_when_due_or_past(fake: FakeTime) -> None:
    c = TickClock(MS, now=fake.now)
    c.start()
    assert c.remaining_s() == pytest.approx(0.001)
    fake.t = c.deadline_ns + 5
    assert c.remaining_s() == 0.0
    c.sleep()
    assert fake.sleeps == []  # nothing to sleep: the tick is due


@pytest.mark.parametrize("late, overruns", [(999_999, 0), (MS, 1), (3 * MS + 1, 1)])
def test_overrun_is_a_tick_a_whole_period_late(fake: FakeTime, late: int, overruns: int) -> None:
    c = TickClock(MS, now=fake.now)
    c.start()
    run_ticks(c, fake, [10], [late])
    assert c.overruns == overruns
    assert c.stats().overruns == overruns


def test_catching_up_after_a_stall_counts_each_missed_deadline(fake: FakeTime) -> None:
    c = TickClock(MS, now=fake.now)
    c.start()
    run_ticks(c, fake, [0], [int(3.5 * MS)])  # woke 3.5 periods late
    for _ in range(3):  # ticks 1..3 are all due at once: no sleep in between
        assert c.remaining_s() == 0.0
        c.begin_tick()
        c.end_tick()
    assert c.lateness.values_us().tolist() == [3500.0, 2500.0, 1500.0, 500.0]
    assert c.overruns == 3
    assert c.remaining_s() == pytest.approx(0.0005)  # caught up: tick 4 is ahead again


def test_stats_percentiles_follow_the_samples(fake: FakeTime) -> None:
    c = TickClock(MS, now=fake.now)
    c.start()
    late = [i * 1000 for i in range(100)]  # 0..99 us
    run_ticks(c, fake, [20_000] * 100, late)
    s = c.stats()
    assert s.ticks == 100
    assert s.late_p50_us == pytest.approx(49.5)
    assert s.late_max_us == pytest.approx(99.0)
    assert s.work_p50_us == pytest.approx(20.0)
    assert set(s.as_dict()) >= {"late_p99_us", "late_p999_us", "overruns"}


def test_stats_of_no_ticks_are_nan_not_an_error(fake: FakeTime) -> None:
    s = TickClock(MS, now=fake.now).stats()
    assert s.ticks == 0 and s.late_p99_us != s.late_p99_us


@pytest.mark.parametrize("spin_ns", [0, 200_000])
def test_spin_only_when_configured(fake: FakeTime, spin_ns: int) -> None:
    c = TickClock(MS, spin_ns=spin_ns, now=fake.now)
    c.start()
    # sleeping stops spin_ns short of the deadline
    assert c.remaining_s() == pytest.approx((MS - spin_ns) / 1e9)
    reads_before = fake.reads

    def ticking_now() -> int:  # time moves 50 us per read while spinning
        fake.t += 50_000
        return fake.now()

    c._now = ticking_now
    c.sleep()
    spin_reads = fake.reads - reads_before - 1  # minus remaining_s's own read
    if spin_ns:
        assert spin_reads >= spin_ns // 50_000 - 1  # it polled the clock through the last part
        assert fake.t >= c.deadline_ns
    else:
        assert spin_reads == 0  # no busy-wait at all without spin_ns


@pytest.mark.parametrize("capacity, n", [(4, 3), (4, 10)])
def test_stats_ring_is_bounded(capacity: int, n: int) -> None:
    ring = StatsRing(capacity)
    for i in range(n):
        ring.add(i * 1000)
    assert len(ring) == n
    values = sorted(ring.values_us().tolist())
    assert len(values) == min(n, capacity)
    assert values == [float(i) for i in range(n - min(n, capacity), n)]  # the newest kept


@given(st.integers(1, 9), st.lists(st.lists(st.integers(0, 10**9), max_size=20), max_size=6))
def test_stats_ring_extend_keeps_what_adding_one_by_one_keeps(capacity, batches) -> None:
    one, many = StatsRing(capacity), StatsRing(capacity)
    for batch in batches:
        for v in batch:
            one.add(v)
        many.extend(np.array(batch, dtype=np.int64))
        assert len(one) == len(many)
        assert sorted(one.values_ns().tolist()) == sorted(many.values_ns().tolist())


@pytest.mark.parametrize("delay_ns,advance_ns", [(30_000, 30_000), (0, 0),
                                                 (500_000, clock_mod.ADVANCE_MAX_NS)])
def test_wake_advance_learns_the_least_wake_up_latency(fake: FakeTime, delay_ns: int,
                                                       advance_ns: int) -> None:
    c = TickClock(MS, now=fake.now)
    c.start()
    w = clock_mod.ADVANCE_WINDOW
    run_ticks(c, fake, [50_000] * w, [delay_ns] * w)
    assert c.advance_ns == advance_ns
    assert list(c.lateness.values_ns()) == [delay_ns] * w  # learnt from the first window
    run_ticks(c, fake, [50_000] * 10, [delay_ns] * 10)
    assert list(c.lateness.values_ns()[w:]) == [delay_ns - advance_ns] * 10  # now on time
    assert c.early == 0 and c.stats().advance_us == advance_ns / 1000


def test_a_quicker_wake_up_begins_early_and_lowers_the_advance(fake: FakeTime) -> None:
    c = TickClock(MS, now=fake.now)
    c.start()
    w = clock_mod.ADVANCE_WINDOW
    run_ticks(c, fake, [0] * w, [30_000] * w)
    assert c.advance_ns == 30_000
    delays = [30_000] * w
    delays[5] = 10_000  # one wake-up 20 us quicker than the rest
    run_ticks(c, fake, [0] * w, delays)
    assert c.early == 1 and c.lateness.values_ns()[w + 5] == -20_000
    assert c.advance_ns == 10_000  # the least of that window
    assert c.deadline_ns == c.t0_ns + 2 * w * MS  # deadlines stay absolute


def test_wake_advance_off_keeps_the_plain_deadline(fake: FakeTime) -> None:
    c = TickClock(MS, now=fake.now, wake_advance=False)
    c.start()
    n = clock_mod.ADVANCE_WINDOW + 10
    run_ticks(c, fake, [0] * n, [30_000] * n)
    assert c.advance_ns == 0 and set(c.lateness.values_ns()) == {30_000}
