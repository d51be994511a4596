"""Acceptance filters on the embedded bus: refused frames are passed over within one recv call."""

from __future__ import annotations

import time
from types import SimpleNamespace

import can
import pytest
from hypothesis import given, settings, strategies as st

from rig.bus.embedded import wire
from rig.bus.embedded.client import Acceptance, EmbeddedBus

WANTED = [{"can_id": 0x181, "can_mask": 0x7FF, "extended": False}]


@pytest.fixture
def pair(tmp_path, monkeypatch, per_frame_path, request):
    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(tmp_path / "rt"))
    timing = request.param
    tx = EmbeddedBus("flt", timing=timing, linger=0.2)
    rx = EmbeddedBus("flt", timing=timing, can_filters=WANTED)
    yield tx, rx
    rx.shutdown()
    tx.shutdown()


def _msg(aid: int, i: int) -> can.Message:
    return can.Message(arbitration_id=aid, data=bytes([i]), is_extended_id=False)


@pytest.mark.parametrize("pair", ["ideal", "bitrate"], indirect=True)
def test_a_refused_frame_first_in_the_queue_does_not_hide_the_next(pair):
    tx, rx = pair
    for i in range(5):
        tx.send(_msg(0x100, i))  # another board's frames, first in the queue
    tx.send(_msg(0x181, 9))
    got, deadline = None, time.monotonic() + 10  # bitrate: handed out at its end of frame
    while got is None and time.monotonic() < deadline:
        got = rx.recv(timeout=0)  # as a board's tick drains its queue: never blocks
        if got is None:
            time.sleep(0.001)
    assert got is not None and got.arbitration_id == 0x181 and got.data[0] == 9
    assert rx.recv(timeout=0.05) is None  # and the refused ones never come out


@pytest.mark.parametrize("pair", ["ideal"], indirect=True)
def test_python_cans_own_recv_would_have_returned_none(pair):
    """The case above is real: BusABC.recv(timeout=0) gives up on a refused first frame (ideal
    timing: both frames wait in the FIFO once send returns; bitrate timing never hands out one)."""
    tx, rx = pair
    tx.send(_msg(0x100, 0))
    tx.send(_msg(0x181, 1))
    assert can.BusABC.recv(rx, timeout=0) is None
    assert rx.recv(timeout=0).arbitration_id == 0x181


@settings(max_examples=300, deadline=None)
@given(filters=st.lists(st.fixed_dictionaries(
           {"can_id": st.integers(0, 0x1FFFFFFF), "can_mask": st.integers(0, 0x1FFFFFFF)},
           optional={"extended": st.booleans()}), min_size=1, max_size=4),
       frames=st.lists(st.tuples(st.integers(0, 0x1FFFFFFF), st.booleans()), max_size=30))
def test_the_acceptance_filter_is_python_cans(filters, frames):
    """Acceptance (its bitmap for standard IDs, its rules for extended) against BusABC's own."""
    accept = Acceptance(filters)
    ref = SimpleNamespace(_filters=filters)  # what BusABC._matches_filters reads
    for aid, ext in frames:
        aid &= 0x1FFFFFFF if ext else 0x7FF
        msg = can.Message(arbitration_id=aid, is_extended_id=ext)
        assert accept(aid, wire.EXT if ext else 0) == can.BusABC._matches_filters(ref, msg), (aid, ext)
