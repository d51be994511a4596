"""Codecs built once from DBC messages: one encode/decode pair per message.

The DBC is parsed with cantools once; each message's layout becomes a table of
shifts, masks and scales over one little-endian ``int`` that two plain closures
walk (no code is generated from the DBC: a user's file is data).  Physical
values in, physical values out, with the DBC's scaling and cantools' rounding
(``round((x - offset) / scale)``), so the bytes equal cantools' ``encode``.

Out of range (outside the signal's DBC [min, max]): saturated to the range and
counted in :attr:`Codec.saturations` (per signal in :attr:`Codec.saturated`),
or :class:`~rig.errors.RangeError` in strict mode.  NaN always raises.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any, Callable, Mapping

from rig.errors import ConfigError, FrameError, RangeError
from rig.protocol import e2e

E2E_SIGNALS = ("CRC", "Counter")


class Codec:
    """The compiled encoder/decoder of one message.

    Attributes:
        name: the DBC message name, e.g. ``"HYD_Command"``.
        frame_id: the arbitration ID (node ID applied).
        length: the DLC in bytes.
        e2e: True if byte 0 is the CRC and byte 1's low nibble the counter.
        cycle_ms: the DBC cycle time (0 = on demand).
        signal_names: every signal, in DBC order (CRC and Counter included).
        ranges: physical (min, max) per signal.
        can_exceed: the signals whose raw bits can decode outside ``ranges``.
        units, comments, choices: per signal, from the DBC.
        saturations: values saturated so far (all signals).
        saturated: values saturated so far, per signal.
    """

    def __init__(self, message: Any, frame_id: int, *, strict: bool = False,
                 compiled: bool = True) -> None:
        self.name: str = message.name
        self.frame_id = frame_id
        self.length: int = message.length
        self.strict = strict
        attrs = message.dbc.attributes if message.dbc else {}
        self.e2e = bool(attrs["E2EProfile"].value) if "E2EProfile" in attrs else False
        self.cycle_ms: int = message.cycle_time or 0
        self.signal_names = tuple(s.name for s in message.signals)
        self.ranges = {s.name: _physical_range(self, s) for s in message.signals}
        # the signals whose raw bits can decode to a value outside their DBC range (the others
        # need no range check after decoding)
        self.can_exceed = frozenset(s.name for s in message.signals
                                    if not _within(_decodable_range(s), self.ranges[s.name]))
        self.units = {s.name: s.unit or "" for s in message.signals}
        self.comments = {s.name: s.comment or "" for s in message.signals}
        self.choices = {s.name: {int(k): str(v) for k, v in s.choices.items()}
                        for s in message.signals if s.choices}
        self.saturations = 0
        self.saturated: Counter[str] = Counter()
        self.encode: Callable[..., bytes]
        self.decode: Callable[[bytes], dict[str, float]]
        self.compiled = False  # whether the common case runs in C (``_codec.c``)
        self.encode, self.decode = _build(self, message, compiled)

    def __repr__(self) -> str:
        return f"Codec({self.name}, 0x{self.frame_id:03X}, {self.length} bytes)"

    def encode_flagged(self, values: Mapping[str, Any],
                       counter: int | None = None) -> tuple[bytes, int]:
        """``encode``, and how many of this call's values were saturated."""
        before = self.saturations
        data = self.encode(values, counter)
        return data, self.saturations - before

    def _saturate(self, name: str, value: Any) -> float:
        """Slow path of encode: a value outside its range (or not a number)."""
        lo, hi = self.ranges[name]
        where = f"frame 0x{self.frame_id:03X} ({self.name}) signal {name}"
        try:
            x = float(value)
        except (TypeError, ValueError) as exc:
            raise RangeError(f"{where}: {value!r} is not a number", self.frame_id) from exc
        if math.isnan(x):
            raise RangeError(f"{where}: NaN cannot be encoded", self.frame_id)
        if lo <= x <= hi:
            return x
        if self.strict:
            raise RangeError(f"{where} = {value!r} outside [{lo:g}, {hi:g}]", self.frame_id)
        self.saturations += 1
        self.saturated[name] += 1
        return lo if x < lo else hi

    def _unknown(self, values: Mapping[str, Any]) -> None:
        extra = sorted(set(values) - set(self.signal_names))
        raise FrameError(f"frame 0x{self.frame_id:03X} ({self.name}) has no signal(s) "
                         f"{', '.join(extra)}; it has {', '.join(self.signal_names)}",
                         self.frame_id)

    def _not_numbers(self, values: Mapping[str, Any]) -> RangeError:
        bad = {k: v for k, v in values.items() if not isinstance(v, (int, float))}
        return RangeError(f"frame 0x{self.frame_id:03X} ({self.name}): signal values must be "
                          f"numbers, got {bad!r}", self.frame_id)

    def reset_saturations(self) -> None:
        """Zero the saturation counters."""
        self.saturations = 0
        self.saturated.clear()


def _raw_bounds(sig: Any) -> tuple[int, int]:
    if sig.is_signed:
        return -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    return 0, (1 << sig.length) - 1


def _decodable_range(sig: Any) -> tuple[float, float]:
    """The physical values the signal's raw bits can carry, low to high."""
    rlo, rhi = _raw_bounds(sig)
    scale, offset = sig.conversion.scale, sig.conversion.offset
    lo, hi = sorted((rlo * scale + offset, rhi * scale + offset))
    return lo, hi


def _within(inner: tuple[float, float], outer: tuple[float, float]) -> bool:
    return outer[0] <= inner[0] and inner[1] <= outer[1]


def _physical_range(codec: Codec, sig: Any) -> tuple[float, float]:
    """The DBC [min, max], checked to be encodable; the raw range where absent."""
    if sig.byte_order != "little_endian" or sig.conversion.is_float or sig.is_multiplexer \
            or sig.multiplexer_ids:
        raise ConfigError(f"frame {codec.name} signal {sig.name}: only little-endian integer "
                          f"signals without multiplexing are compiled")
    rlo, rhi = _raw_bounds(sig)
    scale, offset = sig.conversion.scale, sig.conversion.offset
    ends = _decodable_range(sig)
    lo = ends[0] if sig.minimum is None else sig.minimum
    hi = ends[1] if sig.maximum is None else sig.maximum
    for x in (lo, hi):
        raw = round((x - offset) / scale)
        if not rlo <= raw <= rhi:
            raise ConfigError(f"frame {codec.name} signal {sig.name}: range end {x:g} "
                              f"needs raw {raw}, outside {sig.length} bits")
    return lo, hi


def _default(sig: Any, lo: float, hi: float) -> float:
    if sig.initial is not None:
        return float(sig.initial)
    return min(max(0, lo), hi)


def _build(codec: Codec, message: Any,
           compiled: bool) -> tuple[Callable[..., bytes], Callable[[bytes], dict]]:
    """``(encode, decode)`` of ``message``: plain closures over per-signal tables.

    Encoding saturates out-of-range values (``codec._saturate``) and fills in
    the E2E counter and CRC; decoding checks the DLC.  Rounding and scaling are
    cantools' own, so both sides give its bits and values.  ``compiled``: the
    same tables compiled into ``_codec.Layout`` where it is built, for the common
    case; anything else (and every error) still goes through the closures.
    """
    fid, n, name = codec.frame_id, codec.length, codec.name
    known = frozenset(codec.signal_names)
    sat = codec._saturate
    to_raw: list[tuple[str, int, int, float, float, float, float, float]] = []
    for sig in message.signals:
        if codec.e2e and sig.name in E2E_SIGNALS:
            continue
        lo, hi = codec.ranges[sig.name]
        to_raw.append((sig.name, sig.start, (1 << sig.length) - 1, sig.conversion.scale,
                       sig.conversion.offset, lo, hi, _default(sig, lo, hi)))
    # (name, start, mask, sign bit (0: unsigned), scale, offset); scale None: the raw integer
    to_phys = [(s.name, s.start, (1 << s.length) - 1, 1 << (s.length - 1) if s.is_signed else 0,
                None if s.conversion.scale == 1 and s.conversion.offset == 0 else float(s.conversion.scale),
                float(s.conversion.offset)) for s in message.signals]
    crc = e2e.crc_function(fid, n) if codec.e2e else None
    modulus = e2e.COUNTER_MODULUS

    def encode(values: Mapping[str, Any], counter: int | None = None) -> bytes:
        if not known.issuperset(values):
            codec._unknown(values)
        get = values.get
        v = 0
        try:
            for sname, start, mask, scale, offset, lo, hi, default in to_raw:
                x = get(sname, default)
                if not lo <= x <= hi:
                    x = sat(sname, x)
                v |= (round((x - offset) / scale) & mask) << start
            if crc is None:
                return v.to_bytes(n, "little")
            v |= (get("Counter", 0) if counter is None else counter) % modulus << 8
        except TypeError as exc:  # a value that is no number (None, str): say which frame
            raise codec._not_numbers(values) from exc
        data = v.to_bytes(n, "little")
        return (v | crc(data)).to_bytes(n, "little")

    def decode(data: bytes) -> dict[str, float]:
        if len(data) != n:
            raise FrameError(f"frame 0x{fid:03X} ({name}): DLC {len(data)} but {n} expected", fid)
        v = int.from_bytes(data, "little")
        out: dict[str, float] = {}
        for sname, start, mask, half, scale, offset in to_phys:
            raw = v >> start & mask
            if half:
                raw = (raw ^ half) - half
            out[sname] = raw if scale is None else (raw * scale + offset if offset else raw * scale)
        return out

    layout = _layout(codec, to_raw, to_phys) if compiled else None
    if layout is None:
        return encode, decode
    codec.compiled = True
    layout.fall_back_to(encode, decode)  # everything but the common case, and every error
    return layout.encode_or_fallback, layout.decode_or_fallback


def _layout(codec: Codec, to_raw: list, to_phys: list) -> Any:
    """The message's tables compiled in C, or None (not built, or a layout it does not take:
    more than 8 bytes, a signal of more than 53 bits)."""
    try:
        from rig.protocol import _codec
    except ImportError:
        return None
    table, state, xorout = e2e.crc_parameters(codec.frame_id) if codec.e2e else (None, 0, 0)
    try:
        return _codec.Layout(
            codec.length,
            [(n, start, mask, float(scale), float(offset), float(lo), float(hi), float(default))
             for n, start, mask, scale, offset, lo, hi, default in to_raw],
            [(n, start, mask, half, scale, offset) for n, start, mask, half, scale, offset in to_phys],
            frozenset(codec.signal_names), E2E_SIGNALS[1] if codec.e2e else None, e2e.COUNTER_MODULUS,
            table, state, xorout)
    except (ValueError, OverflowError):
        return None
