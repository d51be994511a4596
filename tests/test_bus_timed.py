"""The bitrate timeline in C (``_fast.Timed``) against the Python one (``timeline.View``).

Every member of a bus must compute the same start and end of frame, bit for
bit, whichever path it runs: the C path of a node beside the Python path of
the server (or of a node with ``HILRIG_PURE_PYTHON=1``).  Any stream of
records (valid, forged, garbage, own, extended, remote, CAN FD), cut
anywhere, with any horizons and any acceptance filter, gives the same frames
at the same times, the same bad runs and the same state.
"""

from __future__ import annotations

import mmap
import os
import socket

import pytest
from hypothesis import given, settings, strategies as st

from rig.bus.embedded import direct, messages, wire
from rig.bus.embedded.client import Acceptance
from rig.bus.embedded.timeline import TX_QUEUE_LIMIT, Timeline, TxQueue, View

pytestmark = pytest.mark.skipif(not direct.available(), reason="no named pipes here")
BITRATE, DATA_BITRATE = 500_000, 2_000_000
T0 = 1000.0  # bus time of the first record
NOW = T0 + 10.0  # the clock as both read it: records stamped later are forged


@pytest.fixture(scope="module")
def fast():
    return pytest.importorskip("rig.bus.embedded._fast", reason="the C path is not built here")


@pytest.fixture(scope="module")
def ends():
    r, w = os.pipe()
    os.set_blocking(r, False)  # as a node's FIFO is
    a, b = socket.socketpair()
    yield r, a.fileno()
    for fd in (r, w):
        os.close(fd)
    a.close()
    b.close()


def _timed(fast, ends, line: Timeline, keep_own: bool):
    m = mmap.mmap(-1, 64)
    return fast.Timed(ends[0], ends[1], ends[0], m, 0, fast.Parser(messages.EmbeddedMessage),
                      "t", line.bitrate, line.duration, 0.0, keep_own)


_frame = st.tuples(
    st.sampled_from([0, 0, 0, wire.EXT, wire.RTR, wire.OWN, wire.EXT | wire.OWN, wire.FD,
                     wire.FD | wire.BRS, wire.EXT | wire.RTR]),
    st.sampled_from([0x100, 0x101, 0x0FF, 0x7FF, 0x000, 0x18FF_0001 & 0x1FFFFFFF]),
    st.integers(0, 8),
    st.floats(0.0, 2e-4),  # gap to the previous send: contention and idle bus both
    st.booleans(),  # a forged time (in the future of the clock)
)
_stream = st.lists(st.one_of(_frame, st.binary(min_size=1, max_size=30).map(lambda b: (b,))),
                   max_size=40)


def _records(stream: list[tuple]) -> bytes:
    out, t = [], T0
    for item in stream:
        if len(item) == 1:
            out.append(item[0])  # junk between records
            continue
        flags, aid, n, gap, forged = item
        aid &= 0x1FFFFFFF if flags & wire.EXT else 0x7FF
        t += gap
        sent = NOW + 5.0 if forged else t
        if flags & wire.FD:
            data = bytes(range(n)) if n <= 8 else bytes(12)
        else:
            data = b"" if flags & wire.RTR else bytes([0xAA]) * n
        out.append(wire.HEADER.pack(wire.FRAME, flags, n, len(data), aid, sent, sent) + data)
    return b"".join(out)


def _settle(view: View, horizon: float) -> None:
    """What View.sync does after it has read the FIFO."""
    view.horizon = max(view.horizon, horizon)
    view._decide(view.horizon)


def _py_take(view: View) -> list[tuple]:
    return [(rec[0] | tag, rec[1], rec[2], sof, eof, rec[3])
            for tag, rec, sof, eof in view.due(float("inf"))]


_filters = st.one_of(st.none(), st.lists(st.fixed_dictionaries(
    {"can_id": st.sampled_from([0x100, 0x0FF, 0x18FF_0001]),
     "can_mask": st.sampled_from([0x7FF, 0x700, 0x1FFFFFFF]),
     "extended": st.sampled_from([None, True, False])}), min_size=1, max_size=3))


@settings(max_examples=400, deadline=None)
@given(stream=_stream, cuts=st.lists(st.integers(0, 3000), max_size=5),
       horizons=st.lists(st.floats(T0, T0 + 0.01), max_size=5), keep_own=st.booleans(),
       filters=_filters, late_filter=st.booleans())
def test_the_c_timeline_gives_the_python_ones_times_bit_for_bit(
        fast, ends, stream, cuts, horizons, keep_own, filters, late_filter):
    line = Timeline(BITRATE, DATA_BITRATE)
    c = _timed(fast, ends, line, keep_own)
    py = View(Timeline(BITRATE, DATA_BITRATE), lambda: (NOW, b""), keep_own=keep_own)
    accept = Acceptance(filters) if filters else None

    def set_filter() -> None:
        py.set_filter(accept)
        c.set_filter(None if accept is None else accept.map, accept)

    if not late_filter:
        set_filter()
    data = _records(stream)
    marks = sorted(x % (len(data) + 1) for x in cuts) + [len(data)]
    last, c_out, py_out, c_bad, py_bad = 0, [], [], 0, 0
    for k, cut in enumerate(marks):
        c_bad += c.feed(data[last:cut], NOW)
        py_bad += py.feed(data[last:cut], NOW)
        last = cut
        if k < len(horizons):
            c.settle(horizons[k])
            _settle(py, horizons[k])
        if late_filter and k == 1:
            set_filter()
        c_out += c.take(float("inf"))
        py_out += _py_take(py)
        assert (c.horizon, c.bus_free, c.pending) == \
            (py.horizon, py.timeline.bus_free, py.timeline.pending)
    c.settle(NOW)
    _settle(py, NOW)
    c_out += c.take(float("inf"))
    py_out += _py_take(py)
    assert c_out == py_out
    assert (c_bad, c.bad) == (py_bad, py.bad)
    assert c.pending == py.timeline.pending == 0


def test_a_timeline_of_another_arbitration_rule_fails_the_comparison(fast, ends):
    """The comparison can fail: an inverted rule decides a contest the other way."""
    contest = [(0, 0x300, 8, 0.0, False), (0, 0x100, 8, 0.0, False), (0, 0x200, 8, 0.0, False)]
    data = _records(contest)
    c = _timed(fast, ends, Timeline(BITRATE), True)
    py = View(Timeline(BITRATE, key=lambda aid, flags: -wire.arbitration_key(aid, flags)),
              lambda: (NOW, b""))
    c.feed(data, NOW)
    py.feed(data, NOW)
    c.settle(NOW)
    _settle(py, NOW)
    c_ids = [r[2] for r in c.take(float("inf"))]
    py_ids = [r[2] for r in _py_take(py)]
    assert c_ids == [0x100, 0x200, 0x300]  # sent together: the lowest ID wins each time
    assert py_ids == [0x300, 0x200, 0x100] != c_ids


def test_the_c_timeline_hands_out_messages_at_the_end_of_frame(fast, ends):
    """Its wait: nothing before the frame's end of frame; then a message with both times."""
    import time
    line = Timeline(BITRATE)
    c = _timed(fast, ends, line, False)
    now = time.monotonic()
    rec = wire.HEADER.pack(wire.FRAME, 0, 8, 8, 0x123, now, now) + bytes(8)
    c.feed(rec)
    c.settle(now)
    got = c(0.0)  # its slot (~250 us at 500 kbit/s) has not ended yet
    if got is None:
        got = c(1.0)
    assert isinstance(got, list) and len(got) == 1
    msg = got[0]
    slot = line.duration((0, 8, 0x123, bytes(8)))
    assert (msg.arbitration_id, msg.sof_timestamp, msg.timestamp) == (0x123, now, now + slot)
    assert time.monotonic() >= now + slot  # handed out at its end of frame, not before
    assert c(0.0) is None  # nothing more


@settings(max_examples=200, deadline=None)
@given(steps=st.lists(st.tuples(st.floats(0.0, 5e-4), st.sampled_from([4.4e-5, 1.1e-4, 2.2e-4])),
                      max_size=700))
def test_the_c_tx_queue_is_the_python_one(fast, ends, steps):
    """The C sender's TX FIFO (``Sender.queue``) against ``timeline.TxQueue``: the same
    answers, full at the same frames, for any send times and slots."""
    m = mmap.mmap(-1, 4096)
    sender = fast.Sender(ends[0], m, ends[0], 0, 32, None, 3000, BITRATE, False)
    py, now, answers = TxQueue(), 0.0, []
    for gap, slot in steps:
        now += gap * 0.01  # mostly faster than the bus: the FIFO fills
        got = sender.queue(now, slot)
        assert got == py.queue(now, slot)
        answers.append(got)
    if len(steps) > TX_QUEUE_LIMIT and max(g for g, _s in steps) * 0.01 < 4.4e-5:
        assert any(a is not None for a in answers)  # it did fill


def test_a_flood_past_every_members_tx_fifo_is_skipped_alike(fast, ends):
    """More frames waiting than every member's full TX FIFO can hold is a forged flood: both
    timelines skip the excess as bad records, so a writer cannot grow a reader's memory."""
    from rig.bus.embedded.timeline import MAX_PENDING
    n = MAX_PENDING + 50
    rec = wire.HEADER.pack(wire.FRAME, 0, 8, 8, 0x100, T0, T0) + bytes(8)  # all at one time
    c = _timed(fast, ends, Timeline(BITRATE), False)
    py = View(Timeline(BITRATE), lambda: (NOW, b""))
    assert c.feed(rec * n, NOW) == py.feed(rec * n, NOW) == n - MAX_PENDING
    assert c.pending == py.timeline.pending == MAX_PENDING - 1  # the first holds the bus
    assert c.bad == py.bad == n - MAX_PENDING
