"""The live view shows the frames still queued when the run stops (a loaded machine's backlog)."""

from __future__ import annotations

import threading

import can

from rig.viewing import live


class _QueuedBus:
    """A bus whose frames are all queued already; recv(0) says when it is empty."""

    def __init__(self, n: int) -> None:
        self.msgs = [can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False)
                     for _ in range(n)]

    def recv(self, timeout=None):
        return self.msgs.pop(0) if self.msgs else None


class _View:
    def __init__(self) -> None:
        self.seen = self.flushes = 0

    def observe(self, msg) -> None:
        self.seen += 1

    def flush(self) -> None:
        self.flushes += 1


def test_a_stop_shows_every_queued_frame_first():
    bus, view, stop = _QueuedBus(900), _View(), threading.Event()
    stop.set()  # the stop came before the live node caught up
    live.stream(bus, view, stop)
    assert view.seen == 900 and view.flushes >= 1 and not bus.msgs


def test_the_drain_is_bounded(monkeypatch):
    class _Endless(_QueuedBus):
        def recv(self, timeout=None):
            return can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False)

    monkeypatch.setattr(live, "DRAIN_S", 0.05)  # a sender that never stops cannot hold the stop
    view, stop = _View(), threading.Event()
    stop.set()
    live.stream(_Endless(0), view, stop)
    assert view.seen > 0
