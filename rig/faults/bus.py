"""A fault-injecting wrapper around any python-can bus (embedded, vcan, real hardware).

Faults act on the frames this node sends (``tx``) and receives (``rx``):
dropped, delayed, duplicated, corrupted, reordered, or the node goes bus-off
for a while; a babbling node floods a high-priority ID from a thread that
sleeps between its frames.  Delayed frames are sent by one timer thread
that waits on a condition, never polling.
"""

from __future__ import annotations

import heapq
import threading
import time
from typing import Iterable

import can

from rig.faults.specs import FaultInjector, FaultKind


class FaultBus(can.BusABC):
    """Wraps ``bus``; ``tx``/``rx`` injectors (either may be None)."""

    def __init__(self, bus: can.BusABC, *, tx: FaultInjector | None = None,
                 rx: FaultInjector | None = None, t0: float | None = None) -> None:
        self._bus = bus
        self._tx = tx
        self._rx = rx
        self._t0 = time.monotonic() if t0 is None else t0
        self._heap: list[tuple[float, int, can.Message]] = []
        self._seq = 0
        self._cond = threading.Condition()
        self._closed = False
        self._rx_pending: list[can.Message] = []
        self.channel_info = f"faults over {bus.channel_info}"
        super().__init__(channel=getattr(bus, "channel", None))
        self._timer = threading.Thread(target=self._run_timer, name="faultbus-timer", daemon=True)
        self._timer.start()
        self._babbler: threading.Thread | None = None
        if tx is not None and any(s.kind == FaultKind.BABBLE for s in tx.specs):
            self._babbler = threading.Thread(target=self._run_babbler, name="faultbus-babble",
                                             daemon=True)
            self._babbler.start()

    def _now(self) -> float:
        return time.monotonic() - self._t0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._tx is None:
            self._bus.send(msg, timeout)
            return
        now = self._now()
        for release, frame in self._tx.process(msg, now):
            if release <= now:
                self._bus.send(frame, timeout)
            else:
                self._schedule(release, frame)

    def _schedule(self, release: float, frame: can.Message) -> None:
        with self._cond:
            heapq.heappush(self._heap, (release, self._seq, frame))
            self._seq += 1
            self._cond.notify()

    def _run_timer(self) -> None:
        with self._cond:
            while not self._closed:
                if not self._heap:
                    self._cond.wait()
                    continue
                wait = self._heap[0][0] - self._now()
                if wait > 0:
                    self._cond.wait(wait)
                    continue
                _, _, frame = heapq.heappop(self._heap)
                try:
                    self._bus.send(frame)
                except can.CanError:
                    pass  # the bus refused a late frame: as a real one would, it is lost

    def _run_babbler(self) -> None:
        assert self._tx is not None
        while not self._closed:
            for frame in self._tx.babble(self._now()):
                try:
                    self._bus.send(frame)
                except can.CanError:
                    break
            time.sleep(0.001)  # sleeps between bursts; rates above 1 kHz come in bursts

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._rx_pending:
            return self._rx_pending.pop(0), False
        msg = self._bus.recv(timeout)
        if msg is None or self._rx is None:
            return msg, False
        out = [frame for _, frame in self._rx.process(msg, self._now())]
        if not out:
            return None, False
        self._rx_pending.extend(out[1:])
        return out[0], False

    def shutdown(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._bus.shutdown()
        super().shutdown()

    @property
    def injected(self) -> Iterable:
        for inj in (self._tx, self._rx):
            if inj is not None:
                yield from inj.log
