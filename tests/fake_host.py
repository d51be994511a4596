"""Fake time and a bus for a node's real-time loop: a host that stalls every process at once."""

from __future__ import annotations

import can


class StallingHost:
    """The clock (``host()`` is now, ns), ``sleep`` and a bus whose ``recv`` hands out ``queue``
    ((time, frame), sorted) at those times.  Over [stall_at, stall_at + stall_ns) the whole host
    stalls: whatever sleeps or waits into it wakes after it."""

    def __init__(self, stall_at: int | None, stall_ns: int) -> None:
        self.ns = 0
        self.stall_at, self.stall_ns = stall_at, stall_ns
        self.stalled = False
        self.queue: list[tuple[int, can.Message]] = []
        self.sent: list[can.Message] = []

    def __call__(self) -> int:
        return self.ns

    def _advance(self, to_ns: int) -> None:
        if self.stall_at is not None and not self.stalled and self.ns < self.stall_at <= to_ns:
            self.stalled = True
            to_ns = max(to_ns, self.stall_at + self.stall_ns)  # the process wakes after the stall
        self.ns = max(self.ns, to_ns)

    def sleep(self, seconds: float) -> None:
        self._advance(self.ns + int(seconds * 1e9) + 1)

    def recv(self, timeout: float) -> can.Message | None:
        if self.queue and self.queue[0][0] <= self.ns + int(timeout * 1e9):
            t, msg = self.queue.pop(0)
            self._advance(t)
            return msg
        self._advance(self.ns + int(timeout * 1e9))
        return None

    def send(self, msg: can.Message) -> None:
        self.sent.append(msg)
