"""The recorder's two messages per frame, encoded without building a protobuf object.

Every frame is written raw (``hilrig.CanFrame``) and, when its ID is known, decoded (one
``double`` per signal). A protobuf object per message, built and serialized, costs about a quarter
of the recorder's work per frame (3.2 of ~14 us here), so what is the same for every frame of a
kind is serialized once, by protobuf itself, and kept: a frame's ID, flags and DLC; its channel; a
message's field tags. Per frame only the timestamp, the data and the signal values are encoded.

- :class:`RawFrames` gives the bytes ``CanFrame(...).SerializeToString()`` gives (proto3: fields
  in number order, a field at its default left out).
- :class:`SignalValues` writes every field, a zero too, where protobuf would leave a zero out: the
  same message to any reader (a proto3 field absent or at its default read alike), 9 bytes more
  per zero before compression.

tests/test_pbwire.py holds both to protobuf's own encoding.
"""

from __future__ import annotations

import struct
from typing import Any, Mapping, Sequence

import can

from rig.recording.schemas import RAW_FRAME

CACHE_MAX = 4096  # kinds of frame kept; a bus of ever new IDs empties it instead of growing it
_LOW = 35  # a timestamp's low 35 bits are its varint's first 5 bytes; the rest changes every 34 s
_LOW_MASK = (1 << _LOW) - 1
_CONTINUED = 0x8080808080
# the raw frame's fields serialized once per kind of frame, and once per channel
_KIND_FIELDS = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "is_fd",
                "bitrate_switch", "error_state_indicator", "dlc")
_CHANNEL_FIELDS = ("channel", "is_rx")


def varint(value: int) -> bytes:
    """Protobuf's base-128 varint of an unsigned 64-bit integer."""
    if not 0 <= value < 1 << 64:
        raise ValueError(f"{value} is outside uint64")
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _raw_layout() -> tuple[bytes, bytes]:
    """The timestamp's and the data's tags, from the schema; the encoder's order checked there
    (timestamp first, then the fields kept per kind, the data, the fields kept per channel)."""
    number = {name: n for n, (name, _type) in enumerate(RAW_FRAME, start=1)}
    kind = [number[f] for f in _KIND_FIELDS]
    channel = [number[f] for f in _CHANNEL_FIELDS]
    if not (number["timestamp_ns"] < min(kind) and max(kind) < number["data"] < min(channel)
            and len(number) == len(kind) + len(channel) + 2):
        raise RuntimeError("hilrig.CanFrame's fields are not in the order RawFrames writes them")
    return varint(number["timestamp_ns"] << 3), varint(number["data"] << 3 | 2)  # varint, bytes


_TIMESTAMP_TAG, _DATA_TAG = _raw_layout()
_DATA_PREFIX = tuple(_DATA_TAG + bytes((n,)) for n in range(128))  # tag and length, to 127 bytes


class RawFrames:
    """``hilrig.CanFrame`` bytes of a ``can.Message``; ``cls`` is its protobuf message class."""

    def __init__(self, cls: Any) -> None:
        self._cls = cls
        # (_KIND_FIELDS, _CHANNEL_FIELDS) -> their serialized fields
        self._kinds: dict[tuple, tuple[bytes, bytes]] = {}
        self._high: int | None = None  # timestamp >> _LOW, and its varint: the timestamp's
        self._high_bytes = b""         # last bytes, the same for 34 s

    def encode(self, timestamp_ns: int, msg: can.Message, data: bytes) -> bytes:
        key = (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame,
               msg.is_fd, msg.bitrate_switch, msg.error_state_indicator, msg.dlc,  # _KIND_FIELDS
               msg.channel, msg.is_rx)  # _CHANNEL_FIELDS
        try:
            head, tail = self._kinds[key]
        except KeyError:
            head, tail = self._kind(key)
        except TypeError:  # a channel that is no key: encoded, not kept
            head, tail = self._fields(key)
        n = len(data)
        body = (_DATA_PREFIX[n] if n < len(_DATA_PREFIX) else _DATA_TAG + varint(n)) + data if n else b""
        # field 1, the timestamp: its low 35 bits spread into 7-bit groups in one go, the high
        # ones' varint kept (a varint built byte by byte is half the encoding's time)
        t = timestamp_ns
        high = t >> _LOW
        if high != self._high:
            if not 0 <= t < 1 << 64:
                raise ValueError(f"timestamp {t} is outside uint64")
            self._high, self._high_bytes = high, varint(high)
        if high:
            low = t & _LOW_MASK
            spread = (low & 0x7F | (low & 0x3F80) << 1 | (low & 0x1FC000) << 2
                      | (low & 0xFE00000) << 3 | (low & 0x7F0000000) << 4) | _CONTINUED
            stamp = _TIMESTAMP_TAG + spread.to_bytes(5, "little") + self._high_bytes
        else:
            stamp = _TIMESTAMP_TAG + varint(t) if t else b""
        return b"".join((stamp, head, body, tail))

    def _fields(self, key: tuple) -> tuple[bytes, bytes]:
        n = len(_KIND_FIELDS)
        head = self._cls(**dict(zip(_KIND_FIELDS, key[:n]))).SerializeToString()
        channel, rx = key[n:]
        tail = self._cls(channel="" if channel is None else str(channel), is_rx=rx).SerializeToString()
        return head, tail

    def _kind(self, key: tuple) -> tuple[bytes, bytes]:
        if len(self._kinds) >= CACHE_MAX:
            self._kinds.clear()
        self._kinds[key] = fields = self._fields(key)
        return fields


class SignalValues:
    """One decoded message's bytes from ``signal -> value``.

    Args:
        cls: the message's protobuf class (fields 1..n, doubles).
        fields: its field names, in field-number order.
        signals: the signal each field holds, in the same order.
    """

    def __init__(self, cls: Any, fields: Sequence[str], signals: Sequence[str]) -> None:
        if len(fields) != len(signals):
            raise ValueError(f"{len(fields)} fields for {len(signals)} signals")
        self._cls = cls
        self._fields = tuple(fields)
        self._signals = tuple(signals)
        tags = [varint(number << 3 | 1) for number in range(1, len(fields) + 1)]  # 64-bit
        self._struct = struct.Struct("<" + "".join(f"{len(t)}sd" for t in tags))
        self._args: list[Any] = [x for tag in tags for x in (tag, 0.0)]

    def encode(self, values: Mapping[str, Any]) -> bytes:
        try:
            self._args[1::2] = [values[s] for s in self._signals]
            return self._struct.pack(*self._args)
        except (KeyError, struct.error):  # a signal the frame lacks, a value not a number
            fields = {f: float(values[s]) for f, s in zip(self._fields, self._signals)
                      if s in values}
            return self._cls(**fields).SerializeToString()
