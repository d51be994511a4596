"""The bus timeline of ``bitrate`` timing: arbitration and bit time, as a pure function.

:class:`Timeline` takes frames in submission order, each with the time it
joined arbitration (its send time), and decides when each holds the bus.
Whenever the bus falls idle at ``t`` with frames waiting, every frame
submitted by ``t`` contends and the lowest :func:`wire.arbitration_key` wins
(equal keys: first submitted); a frame submitted while the bus is idle and
nothing waits starts at its send time.  A frame's slot is its
``bitlen.frame_bits(...).duration_s`` (EOF plus the 3-bit intermission), and
a frame that waited starts the moment the previous slot ends.

A decision at ``t`` may be taken only once every frame submitted by ``t`` is
known: :meth:`Timeline.advance` takes that ``horizon``.  The same input
(frames, send times, horizons at or past each decision) gives the same
start and end times, bit for bit, in every process: so the server and every
direct node run their own copy and agree.

:class:`View` is one member's copy fed from its direct FIFO
(:mod:`rig.bus.embedded.direct`); each member computes every frame's slot
itself (a difference of two bus times would lose its last bits).  A node
with the C module runs its twin, ``_fast.Timed`` (the same floats, bit for
bit: tests/test_bus_timed.py); the server runs this one.  Records
are checked as any received
record (:func:`messages.split_frames`); a send time outside
``(last send time, now]`` is taken as the last one, so a forged record
wrecks only this member's view.
"""

from __future__ import annotations

import heapq
import time
from collections import deque
from typing import Any, Callable

from rig.bus.bitlen import frame_bits
from rig.bus.embedded import messages, wire

TX_QUEUE_LIMIT = 256  # frames a node may have waiting (its TX FIFO); beyond, its sends wait
# every member's TX FIFO full (64 members: direct.MAX_NODES): a record beyond is forged, skipped
MAX_PENDING = 64 * TX_QUEUE_LIMIT
# (flags, dlc, arbitration_id, data): a frame as the timeline holds it
Record = tuple[int, int, int, bytes]


class TxQueue:
    """A node's TX FIFO, its frames counted as if it were alone on the bus.

    Each frame starts when its previous one ends, or when sent: a lower bound,
    since others' frames only delay its own.  (The C sender keeps its own,
    ``_fast.Sender.queue``, with the same rule.)
    """

    def __init__(self, limit: int = TX_QUEUE_LIMIT) -> None:
        self.limit = limit
        self._ends: deque[float] = deque()

    def queue(self, now: float, slot: float) -> float | None:
        """The frame's ``slot`` joins the FIFO (None), or it is full until the time returned."""
        ends = self._ends
        while ends and ends[0] <= now:
            ends.popleft()
        if len(ends) >= self.limit:
            return ends[0]
        ends.append((max(now, ends[-1]) if ends else now) + slot)
        return None


class Timeline:
    """One bus's arbitration and bit timing; see the module's docstring."""

    def __init__(self, bitrate: int, data_bitrate: int | None = None,
                 key: Callable[[int, int], int] = wire.arbitration_key) -> None:
        """``key``: arbitration priority of (arbitration_id, flags), lower wins."""
        self.bitrate = bitrate
        self.data_bitrate = data_bitrate or bitrate
        self._key = key
        self._arrivals: deque[tuple[float, int, Any, Record, float]] = deque()  # by send time
        self._contending: list[tuple[int, int, float, Any, Record]] = []  # by key, seq, slot
        self._seq = 0
        self.bus_free = 0.0  # when the last decided frame's slot ends
        self._durations: dict[Record, float] = {}
        fast = wire.fast_module()
        self._bits = None if fast is None else getattr(fast, "classic_bits", None)

    def duration(self, rec: Record) -> float:
        """The slot of a frame (flags, dlc, arbitration_id, data), seconds."""
        flags, dlc, aid, data = rec
        if self._bits is not None and not flags & wire.FD:  # C: the same count, 25x faster
            return self._bits(aid, flags & wire.EXT, flags & wire.RTR, dlc, data) / self.bitrate
        d = self._durations.get(rec)
        if d is None:
            if len(self._durations) > 8192:
                self._durations.clear()
            d = self._durations[rec] = frame_bits(
                aid, data, extended=bool(flags & wire.EXT), remote=bool(flags & wire.RTR),
                fd=bool(flags & wire.FD), brs=bool(flags & wire.BRS),
                dlc=dlc).duration_s(self.bitrate, self.data_bitrate)
        return d

    def submit(self, rec: Record, ready: float, tag: Any = None) -> None:
        """A frame that joins arbitration at ``ready`` (not before the last one's)."""
        self._seq += 1
        self._arrivals.append((ready, self._seq, tag, rec, self.duration(rec)))

    @property
    def pending(self) -> int:
        """Frames submitted and not yet on the wire."""
        return len(self._arrivals) + len(self._contending)

    def waiting(self) -> list[tuple[Any, Record]]:
        """(tag, record) of every frame submitted and not yet on the wire."""
        return [(a[2], a[3]) for a in self._arrivals] + [(c[3], c[4]) for c in self._contending]

    def next_decision(self) -> float | None:
        """When the next frame starts, if no other contends first (None: nothing waits)."""
        if self._contending:
            return self.bus_free  # they have waited since the last decision
        if self._arrivals:
            return max(self.bus_free, self._arrivals[0][0])
        return None

    def advance(self, horizon: float) -> list[tuple[Any, Record, float, float]]:
        """Decide every start at or before ``horizon``: ``(tag, record, sof, eof)`` each.

        ``horizon``: every frame submitted at or before it has been submitted.
        A decided frame is final.
        """
        out = []
        arrivals, contending = self._arrivals, self._contending
        while True:
            t = self.next_decision()
            if t is None or t > horizon:
                return out
            while arrivals and arrivals[0][0] <= t:
                _ready, seq, tag, rec, slot = arrivals.popleft()
                heapq.heappush(contending, (self._key(rec[2], rec[0]), seq, slot, tag, rec))
            _key, _seq, slot, tag, rec = heapq.heappop(contending)
            eof = t + slot
            self.bus_free = eof
            out.append((tag, rec, t, eof))


class View:
    """One direct member's timeline, fed from its FIFO (every submission, in order).

    ``sync``: a callable that holds the bus lock, reads the clock and returns
    ``(now, FIFO bytes)``: after it, every frame sent by ``now`` is known.
    """

    def __init__(self, timeline: Timeline, sync: Callable[[], tuple[float, bytes]],
                 min_time: float = 0.0, own_tag: Callable[[], Any] | None = None,
                 on_decide: Callable[[Record, float, float], None] | None = None,
                 keep_own: bool = True) -> None:
        """``own_tag``: the tag of a record marked OWN (default: the flag); ``on_decide``:
        called with each frame's (record, sof, eof) as it is decided; ``keep_own``: False:
        frames marked OWN are timed, never handed out (no wake-up at their eof)."""
        self._keep_own = keep_own
        # the acceptance filter, (arbitration_id, flags) -> bool: frames it refuses are timed
        # (they hold the bus) but never handed out, so this node never wakes at their eof
        self.wanted: Callable[[int, int], bool] | None = None
        self._wanted_pending = 0  # frames submitted, not yet decided, that pass it
        self.timeline = timeline
        self._sync = sync
        self._own_tag = own_tag
        self._on_decide = on_decide
        self._min_time = min_time
        self._buf = bytearray()
        self._skipping = False
        self.bad = 0  # runs of bytes that were no valid record
        self.horizon = 0.0  # every frame sent by then is known
        self._last = 0.0  # the last send time taken
        self.decided: deque[tuple[Any, Record, float, float]] = deque()  # by eof

    def feed(self, data: bytes, now: float | None = None) -> int:
        """Records read from the FIFO; returns the bad runs among them."""
        if not data:
            return 0
        buf = self._buf
        buf += data
        records, used, bad, self._skipping = messages.split_frames(buf, self._skipping,
                                                                   self._min_time)
        del buf[:used]
        if records:
            now = time.monotonic() if now is None else now
            submit, last, own_tag = self.timeline.submit, self._last, self._own_tag
            for flags, dlc, aid, sent, _t2, payload in records:
                if self.timeline.pending >= MAX_PENDING:  # a flood costs its writer's frames
                    bad += 1
                    continue
                # writers stamp under the bus lock, so honest times rise along the FIFO;
                # any other joins at the last one's: it moves no decision, nor the horizon
                if last < sent <= now:
                    last = sent
                tag = flags & wire.OWN
                if tag and own_tag is not None:
                    tag = own_tag()
                rec = (flags & ~wire.OWN, dlc, aid, payload)
                self._wanted_pending += self._hands_out(tag, rec)
                submit(rec, last, tag)
            self._last = last
            self.horizon = max(self.horizon, last)
        self.bad += bad
        self._decide(self.horizon)
        return bad

    def set_filter(self, wanted: Callable[[int, int], bool] | None) -> None:
        """A new acceptance filter (None: every frame); the frames waiting are counted anew."""
        self.wanted = wanted
        self._wanted_pending = sum(self._hands_out(t, r) for t, r in self.timeline.waiting())

    def _hands_out(self, tag: Any, rec: Record) -> bool:
        """Whether this member hands the frame out (own frames if kept; the filter's)."""
        if tag and not self._keep_own:
            return False
        return self.wanted is None or self.wanted(rec[2], rec[0])

    def _decide(self, horizon: float) -> None:
        got = self.timeline.advance(horizon)
        if got:
            if self.wanted is None and self._keep_own:
                mine = got
            else:
                mine = [g for g in got if self._hands_out(g[0], g[1])]
            self._wanted_pending -= len(mine)
            self.decided.extend(mine)
            if self._on_decide is not None:
                for _tag, rec, sof, eof in got:
                    self._on_decide(rec, sof, eof)

    def need_sync(self, now: float) -> bool:
        """Whether a decision is due by ``now`` that the frames known cannot settle."""
        t = self.timeline.next_decision()
        return t is not None and self.horizon < t <= now

    def sync(self) -> int:
        """Take the lock, read the rest of the FIFO, decide up to now; the bad runs read."""
        now, data = self._sync()
        bad = self.feed(data, now)
        self.horizon = max(self.horizon, now)
        self._decide(self.horizon)
        return bad

    def wake(self) -> float | None:
        """The next time this view needs attention without a new record (None: never)."""
        # past the horizon a sync is due then, unless no frame waiting is one to hand out
        t = self.timeline.next_decision() if self._wanted_pending > 0 else None
        eof = self.decided[0][3] if self.decided else None
        return min((x for x in (t, eof) if x is not None), default=None)

    def due(self, now: float) -> list[tuple[Any, Record, float, float]]:
        """The decided frames whose slot ended by ``now``, in bus order."""
        out, decided = [], self.decided
        while decided and decided[0][3] <= now:
            out.append(decided.popleft())
        return out


def clamp(sent: float, now: float) -> float:
    """A send time from a socket: itself if within (now - 1 s, now], else ``now``."""
    return sent if now - 1.0 < sent <= now else now  # NaN fails both
