"""Received frames as python-can messages: built by the C parser or by can.Message.__init__.

:class:`EmbeddedMessage` is what the embedded bus hands out; ``timestamp`` is
the end of the frame's bus slot and ``sof_timestamp`` its start of frame, in
epoch seconds: the records' CLOCK_MONOTONIC times plus the bus's
:func:`epoch_offset`.

Every record a node reads is checked before it becomes a message
(:func:`frame_ok`; a FIFO is writable by any process of this user): one that
is not a valid FRAME record is skipped up to the next byte that can start
one, and each run of skipped bytes counts as one bad record.  The C parser
(``_fast.Parser``) follows the same rules; tests/test_bus_fast.py holds both
to it on any byte stream.
"""

from __future__ import annotations

import functools
import inspect
import time
from typing import Any

import can

from rig.bus.embedded import wire
from rig.errors import FrameError


class EmbeddedMessage(can.Message):
    """A received frame with its start-of-frame bus time as well."""

    __slots__ = ("sof_timestamp",)


# can.Message's parameters in python-can 4's order.  Twelve keywords cost four times
# what positional arguments do, on every received frame; if a python-can release
# reorders them, the keywords are used instead.
MESSAGE_ARGS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame",
                 "is_error_frame", "channel", "dlc", "data", "is_fd", "is_rx", "bitrate_switch",
                 "error_state_indicator")


def message_factory() -> Any:
    if tuple(inspect.signature(can.Message.__init__).parameters)[1:13] == MESSAGE_ARGS:
        return EmbeddedMessage
    return lambda *args: EmbeddedMessage(**dict(zip(MESSAGE_ARGS, args)))


new_message = message_factory()


def epoch_offset() -> float:
    """``time.time() - time.monotonic()`` now, to well under a microsecond.

    The reading pair with the shortest gap of a few: a preemption between the
    two readings would shift every timestamp of the bus.
    """
    best_gap, offset = float("inf"), 0.0
    for _ in range(5):
        t0 = time.monotonic()
        wall = time.time()
        t1 = time.monotonic()
        if t1 - t0 < best_gap:
            best_gap, offset = t1 - t0, wall - (t0 + t1) / 2
    return offset


def c_parser(offset: float = 0.0, min_time: float = 0.0) -> Any:
    """A C parser of FRAME records (``_fast.Parser``) adding ``offset`` to times, or None.

    ``min_time``: records that start earlier are not valid (see :func:`frame_ok`).

    None where :func:`wire.fast_module` gives none, or where this python-can's
    Message has other fields than the ones it fills.  One per bus: it holds
    the bus's offset and its count of bad records.
    """
    fast = wire.fast_module()
    if fast is None or not _parser_fits(fast):
        return None
    return fast.Parser(EmbeddedMessage, offset, min_time)


@functools.cache
def _parser_fits(fast: Any) -> bool:
    try:
        fast.Parser(EmbeddedMessage)
    except ValueError:  # a python-can whose Message has other fields
        return False
    return True


# above any reading of CLOCK_MONOTONIC (uptime in s); rejects infinities
TIME_LIMIT = 1e12
# longer than any frame: 64 bytes of CAN FD without BRS at the slowest bitrate, 1 kbit/s,
# take 736 bits (bitlen.worst_case_bits), 0.74 s
MAX_FRAME_S = 1.0
# a node's records start after it joined, less a frame in flight: this long before its open
JOIN_SLACK_S = 10.0


def frame_ok(kind: int, flags: int, dlc: int, length: int, aid: int, sof: float,
             eof: float, min_time: float = 0.0) -> bool:
    """Whether a record header is a FRAME record a node may receive.

    Its frame passes :func:`wire.check_frame` on a CAN FD bus (flag ``OWN``
    aside); ``min_time <= sof <= eof <= sof + MAX_FRAME_S`` and
    ``eof < TIME_LIMIT`` (NaN fails every comparison).  The times matter most
    where garbage is skipped: bytes that happen to look like a header rarely
    hold two such times.
    """
    if kind != wire.FRAME or not min_time <= sof <= eof <= sof + MAX_FRAME_S \
            or not eof < TIME_LIMIT:
        return False
    if not flags:
        return aid <= 0x7FF and dlc == length <= 8
    try:
        wire.check_frame(aid, flags & ~wire.OWN, dlc, length, True)
    except FrameError:
        return False
    return True


def split_frames(buf: bytes | bytearray, skipping: bool = False, min_time: float = 0.0
                 ) -> tuple[list[tuple], int, int, bool]:
    """The valid FRAME records at the start of ``buf``: ``(records, used, bad, skipping)``.

    Each record is ``(flags, dlc, arbitration_id, sof, eof, payload)``; a
    valid record cut at the end stays for the next read.  Anything else is
    skipped to the next byte that can start a record (kind ``FRAME``);
    ``bad`` counts the runs of skipped bytes.  ``skipping``: the last call
    ended inside such a run (pass what it returned); ``min_time``: see
    :func:`frame_ok`.
    """
    out, off, n, bad, unpack = [], 0, len(buf), 0, wire.HEADER.unpack_from
    while n - off >= _HSIZE:
        kind, flags, dlc, length, aid, sof, eof = unpack(buf, off)
        if not frame_ok(kind, flags, dlc, length, aid, sof, eof, min_time):
            if not skipping:
                bad, skipping = bad + 1, True
            nxt = buf.find(_KIND_FRAME, off + 1)
            off = n if nxt < 0 else nxt
            continue
        skipping = False
        end = off + _HSIZE + length
        if end > n:
            break
        out.append((flags, dlc, aid, sof, eof, bytes(buf[off + _HSIZE:end])))
        off = end
    return out, off, bad, skipping


_HSIZE = wire.HEADER.size
_KIND_FRAME = bytes((wire.FRAME,))


def from_record(channel: Any, flags: int, dlc: int, aid: int, sof: float, eof: float,
             payload: bytes) -> EmbeddedMessage:
    """The received frame of a FRAME record (times already in epoch seconds)."""
    if flags:
        msg = new_message(eof, aid, flags & wire.EXT != 0, flags & wire.RTR != 0, False,
                           channel, dlc, payload, flags & wire.FD != 0, not flags & wire.OWN,
                           flags & wire.BRS != 0, flags & wire.ESI != 0)
    else:  # a classic data frame with an 11-bit ID, most frames: constants save 2,000
        # of a send+receive's ~50,000 instructions (callgrind)
        msg = new_message(eof, aid, False, False, False, channel, dlc, payload, False, True,
                           False, False)
    msg.sof_timestamp = sof
    return msg
