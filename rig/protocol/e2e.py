"""End-to-end protection in the manner of AUTOSAR E2E Profile 1.

Layout of a protected frame: byte 0 is the CRC-8 SAE J1850 (poly 0x1D, init 0xFF,
xorout 0xFF) over the data ID (the frame's arbitration ID, low byte then high
byte, Profile 1's "both" mode) followed by bytes 1..n-1; the low nibble of byte 1
is the alive counter.

Counter choice: Profile 1's 0..14 (:data:`COUNTER_MODULUS` = 15).  A sender
passes any tick index ``k`` and the frame carries ``k % 15``; a received counter
of 15 is never valid and is classified :attr:`E2EStatus.CRC_ERROR` (an invalid
frame), as a real Profile 1 receiver would reject it.

The receiver returns an :class:`E2EResult` ``(status, lost, counter)``; ``lost``
is the number of frames missed before this one (only non-zero for
``WRONG_SEQUENCE``).
"""

from __future__ import annotations

import enum
import functools
import struct
from functools import lru_cache
from typing import Callable, Mapping, NamedTuple

from rig.errors import ConfigError, FrameError

COUNTER_MODULUS = 15
_POLY, _INIT, _XOROUT = 0x1D, 0xFF, 0xFF


@lru_cache(maxsize=None)
def _tables() -> dict[str, bytes]:
    """CRC-8 tables: one byte per step (T), two bytes per step (U), and the
    same with the final xorout folded in (TX, UX), so the last step needs no xor."""
    t = bytearray(256)
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ _POLY) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        t[i] = c
    # U[x | y << 8] = state after bytes x then y, starting from state 0 (x already xored with it)
    u = bytes(t[t[i & 0xFF] ^ (i >> 8)] for i in range(65536))
    return {"T": bytes(t), "TX": bytes(c ^ _XOROUT for c in t), "U": u,
            "UX": bytes(c ^ _XOROUT for c in u)}


def crc8_sae_j1850(data: bytes, init: int = _INIT, *, final: bool = True) -> int:
    """CRC-8 SAE J1850 of ``data`` (check value of b"123456789" is 0x4B)."""
    t = _tables()["T"]
    c = init
    for b in data:
        c = t[c ^ b]
    return c ^ _XOROUT if final else c


def crc_parameters(data_id: int) -> tuple[bytes, int, int]:
    """``(table, state, xorout)`` of a byte-wise CRC of ``data_id``'s frames: ``c = state``,
    ``c = table[c ^ b]`` for bytes 1..n-1, then ``c ^ xorout`` (the C codec's form)."""
    return _tables()["T"], _data_id_state(data_id), _XOROUT


def _data_id_state(data_id: int) -> int:
    if not 0 <= data_id <= 0xFFFF:
        raise ConfigError(f"E2E data ID 0x{data_id:X} does not fit in 16 bits")
    return crc8_sae_j1850(bytes((data_id & 0xFF, data_id >> 8)), final=False)


def e2e_crc(data_id: int, data: bytes) -> int:
    """The Profile 1 CRC of a frame (``data`` with its byte 0, which is skipped)."""
    return crc8_sae_j1850(bytes(data[1:]), _data_id_state(data_id))


@lru_cache(maxsize=1024)  # bounded: a babbling node may send any ID and length
def crc_function(data_id: int, length: int) -> Callable[[bytes], int]:
    """``f(data) -> crc`` for frames of ``length`` bytes with ``data_id`` (byte 0 skipped).

    Byte-wise in C where ``rig.protocol._codec`` is built, else :func:`python_crc_function`
    (the reference; tests/test_protocol_e2e.py holds the two to the same CRCs).
    """
    try:
        from rig.protocol import _codec
    except ImportError:
        return python_crc_function(data_id, length)
    _check_length(data_id, length)
    return functools.partial(_codec.crc, *crc_parameters(data_id), length)


def _check_length(data_id: int, length: int) -> None:
    if length < 2:
        raise ConfigError(f"E2E frame 0x{data_id:03X} needs at least 2 bytes, has {length}")


def python_crc_function(data_id: int, length: int) -> Callable[[bytes], int]:
    """:func:`crc_function` in Python: two bytes per table step (``U``), the final
    xorout folded into the last step's table (``UX``, or ``TX`` for an odd last byte)."""
    _check_length(data_id, length)
    tables = _tables()
    u, odd = tables["U"], (length - 1) % 2
    last = tables["TX"] if odd else tables["UX"]
    state = _data_id_state(data_id)
    unpack = struct.Struct("<x" + "H" * ((length - 1) // 2) + "B" * odd).unpack

    def crc(data: bytes) -> int:
        c = state
        steps = unpack(data)
        for w in steps[:-1]:
            c = u[w ^ c]
        return last[steps[-1] ^ c]

    return crc


def protect(data_id: int, data: bytes, counter: int) -> bytes:
    """``data`` with the counter (``counter % 15``) and the CRC written in."""
    if len(data) < 2:
        raise FrameError(f"frame 0x{data_id:03X}: {len(data)} bytes cannot carry E2E", data_id)
    out = bytearray(data)
    out[1] = out[1] & 0xF0 | counter % COUNTER_MODULUS
    out[0] = crc_function(data_id, len(out))(out)
    return bytes(out)


class E2EStatus(enum.Enum):
    """Receiver classification of one frame (or of a silent ID, for TIMEOUT)."""

    INITIAL = "initial"            # first valid frame of an ID (or first after a timeout)
    OK = "ok"                      # counter advanced by exactly 1
    REPEATED = "repeated"          # same counter as the last valid frame: not new data
    WRONG_SEQUENCE = "wrong_sequence"  # counter jumped: ``lost`` frames missed
    CRC_ERROR = "crc_error"        # CRC mismatch or invalid counter 15: discard
    TIMEOUT = "timeout"            # no valid frame within the configured time


class E2EResult(NamedTuple):
    """What :meth:`E2EReceiver.check` found; ``counter`` is None for CRC errors."""

    status: E2EStatus
    lost: int = 0
    counter: int | None = None

    @property
    def valid(self) -> bool:
        """True if the frame carries new, intact data (INITIAL, OK, WRONG_SEQUENCE)."""
        return self.status in _NEW_DATA


_NEW_DATA = frozenset({E2EStatus.INITIAL, E2EStatus.OK, E2EStatus.WRONG_SEQUENCE})
_CRC_ERROR = E2EResult(E2EStatus.CRC_ERROR)
_TIMEOUT = E2EResult(E2EStatus.TIMEOUT)
# every other result, prebuilt: a NamedTuple costs more to create than the check itself
_INITIAL = tuple(E2EResult(E2EStatus.INITIAL, 0, c) for c in range(COUNTER_MODULUS))
_REPEATED = tuple(E2EResult(E2EStatus.REPEATED, 0, c) for c in range(COUNTER_MODULUS))
_ADVANCED = tuple(tuple(E2EResult(E2EStatus.OK if delta == 1 else E2EStatus.WRONG_SEQUENCE,
                                  delta - 1, c) for c in range(COUNTER_MODULUS))
                  for delta in range(COUNTER_MODULUS))  # [delta][counter]; delta 0 unused


class _Track:
    __slots__ = ("counter", "time", "limit", "timed_out", "last", "length", "crc")

    def __init__(self, counter: int, time: float | None, limit: float | None,
                 length: int, crc: Callable[[bytes], int]) -> None:
        self.counter = counter
        self.time = time
        self.limit = limit
        self.timed_out = False
        self.last = _INITIAL[counter]
        self.length, self.crc = length, crc  # the CRC of this ID's usual length, at hand


class E2EReceiver:
    """Per-ID E2E state of a receiver.

    Args:
        timeout_s: a frame ID with no new valid frame for longer than this is
            TIMEOUT (see :meth:`check_timeout`); None: no timeouts.
        timeouts: per-ID overrides of ``timeout_s``.

    Time is whatever clock the caller passes as ``now`` (bus timestamps,
    simulated time); the receiver reads no clock itself.
    """

    def __init__(self, timeout_s: float | None = None,
                 timeouts: Mapping[int, float] | None = None) -> None:
        self.timeout_s = timeout_s
        self.timeouts = dict(timeouts or {})
        self._tracks: dict[int, _Track] = {}

    def _timeout(self, frame_id: int) -> float | None:
        return self.timeouts.get(frame_id, self.timeout_s)

    def check(self, frame_id: int, data: bytes, now: float | None = None) -> E2EResult:
        """Classify one received frame of ``frame_id``; ``now`` enables timeouts.

        Raises:
            FrameError: ``data`` is shorter than the 2-byte E2E header.
        """
        n = len(data)
        if n < 2:
            raise FrameError(f"frame 0x{frame_id:03X}: {n} bytes cannot carry E2E", frame_id)
        track = self._tracks.get(frame_id)
        crc = track.crc if track is not None and track.length == n else crc_function(frame_id, n)
        if crc(data) != data[0]:
            return _CRC_ERROR
        counter = data[1] & 0x0F
        if counter >= COUNTER_MODULUS:
            return _CRC_ERROR
        if track is None or track.timed_out or (
                now is not None and track.limit is not None and track.time is not None
                and now - track.time > track.limit):
            self._tracks[frame_id] = _Track(counter, now, self._timeout(frame_id), n, crc)
            return _INITIAL[counter]
        delta = (counter - track.counter) % COUNTER_MODULUS
        if delta == 0:
            result = _REPEATED[counter]  # not new data: the time is not refreshed
        else:
            result = _ADVANCED[delta][counter]
            track.counter = counter
            track.time = now
        track.last = result
        return result

    def check_timeout(self, now: float) -> list[int]:
        """The frame IDs that timed out since the last call (each reported once).

        An ID times out when its last new valid frame is older than its timeout;
        its next valid frame is INITIAL again.
        """
        out = []
        for frame_id, track in self._tracks.items():
            if (not track.timed_out and track.limit is not None and track.time is not None
                    and now - track.time > track.limit):
                track.timed_out = True
                track.last = _TIMEOUT
                out.append(frame_id)
        return out

    def last(self, frame_id: int) -> E2EResult | None:
        """The last classification of ``frame_id`` (TIMEOUT once timed out)."""
        track = self._tracks.get(frame_id)
        return track.last if track is not None else None

    def reset(self, frame_id: int | None = None) -> None:
        """Forget one ID's state (or all): its next frame is INITIAL."""
        if frame_id is None:
            self._tracks.clear()
        else:
            self._tracks.pop(frame_id, None)


STALE_LOST = 7      # a counter jump this far (or more) may be a late frame rather than losses


def is_stale(lost: int, elapsed_ticks: float) -> bool:
    """A counter jump of ``lost`` + 1 that arrived too soon for that many frames: a late frame.

    A 4-bit counter cannot tell "7..13 frames lost" from "1..7 frames late";
    the time since the last good frame can (a loss of L frames takes L + 1 periods).
    """
    return lost >= STALE_LOST and elapsed_ticks < (lost + 1) / 2
