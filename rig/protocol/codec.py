"""Codecs compiled from DBC messages: one specialised encode/decode per message.

The DBC is parsed with cantools once; for each message a Python function source
is generated from its signal layout (shifts and masks over one little-endian
``int``, constants inlined, the E2E CRC unrolled) and exec'd once.  Physical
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
        units, comments, choices: per signal, from the DBC.
        saturations: values saturated so far (all signals).
        saturated: values saturated so far, per signal.
    """

    def __init__(self, message: Any, frame_id: int, *, strict: bool = False) -> None:
        self.name: str = message.name
        self.frame_id = frame_id
        self.length: int = message.length
        self.strict = strict
        attrs = message.dbc.attributes if message.dbc else {}
        self.e2e = bool(attrs["E2EProfile"].value) if "E2EProfile" in attrs else False
        self.cycle_ms: int = message.cycle_time or 0
        self.signal_names = tuple(s.name for s in message.signals)
        self.ranges = {s.name: _physical_range(self, s) for s in message.signals}
        self.units = {s.name: s.unit or "" for s in message.signals}
        self.comments = {s.name: s.comment or "" for s in message.signals}
        self.choices = {s.name: {int(k): str(v) for k, v in s.choices.items()}
                        for s in message.signals if s.choices}
        self.saturations = 0
        self.saturated: Counter[str] = Counter()
        self.encode: Callable[..., bytes]
        self.decode: Callable[[bytes], dict[str, float]]
        self.encode, self.decode = _compile(self, message)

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


def _physical_range(codec: Codec, sig: Any) -> tuple[float, float]:
    """The DBC [min, max], checked to be encodable; the raw range where absent."""
    if sig.byte_order != "little_endian" or sig.conversion.is_float or sig.is_multiplexer \
            or sig.multiplexer_ids:
        raise ConfigError(f"frame {codec.name} signal {sig.name}: only little-endian integer "
                          f"signals without multiplexing are compiled")
    rlo, rhi = _raw_bounds(sig)
    scale, offset = sig.conversion.scale, sig.conversion.offset
    ends = sorted((rlo * scale + offset, rhi * scale + offset))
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


def _raw_expr(sig: Any, x: str) -> str:
    """Source of cantools' physical-to-raw conversion of variable ``x``."""
    scale, offset = sig.conversion.scale, sig.conversion.offset
    if scale == 1 and offset == 0:
        return f"round({x})"
    shifted = f"({x} - {offset!r})" if offset else x
    return f"round({shifted} / {scale!r})"


def _phys_expr(sig: Any, v: str) -> str:
    """Source of the raw-to-physical conversion of the signal's bits in ``v``."""
    mask = (1 << sig.length) - 1
    raw = f"({v} >> {sig.start} & {mask:#x})" if sig.start else f"({v} & {mask:#x})"
    if sig.is_signed:
        half = 1 << (sig.length - 1)
        raw = f"(({raw} ^ {half:#x}) - {half:#x})"
    scale, offset = sig.conversion.scale, sig.conversion.offset
    if scale == 1 and offset == 0:
        return raw
    out = f"{raw} * {float(scale)!r}"
    return f"{out} + {float(offset)!r}" if offset else out


def generate_source(codec: Codec, message: Any) -> str:
    """The Python source of ``_factory(codec) -> (encode, decode)`` for ``message``."""
    fid, n = codec.frame_id, codec.length
    enc = ["    def encode(values, counter=None):",
           "      try:",
           "        if not KNOWN.issuperset(values):",
           "            codec._unknown(values)",
           "        get = values.get"]
    parts = []
    for i, sig in enumerate(message.signals):
        if codec.e2e and sig.name in E2E_SIGNALS:
            continue
        lo, hi = codec.ranges[sig.name]
        enc += [f"        x = get({sig.name!r}, {_default(sig, lo, hi)!r})",
                f"        if not {lo!r} <= x <= {hi!r}:",
                f"            x = sat({sig.name!r}, x)"]
        mask = (1 << sig.length) - 1
        raw = _raw_expr(sig, "x")
        enc.append(f"        r{i} = {raw} & {mask:#x}" if sig.is_signed else f"        r{i} = {raw}")
        parts.append(f"r{i} << {sig.start}" if sig.start else f"r{i}")
    if codec.e2e:
        enc += ["        if counter is None:",
                "            counter = get('Counter', 0)",
                f"        v = counter % {e2e.COUNTER_MODULUS} << 8"
                + "".join(f" | {p}" for p in parts),
                f"        return (v | {e2e.crc_expression(fid, n)}).to_bytes({n}, 'little')"]
    else:
        enc.append(f"        return ({' | '.join(parts) or '0'}).to_bytes({n}, 'little')")
    # a value that is no number (None, str) fails a comparison: say which frame
    enc += ["      except TypeError as exc:",
            "        raise codec._not_numbers(values) from exc"]
    fields = ", ".join(f"{s.name!r}: {_phys_expr(s, 'v')}" for s in message.signals)
    dec = ["    def decode(data):",
           f"        if len(data) != {n}:",
           f"            raise FrameError('frame 0x{fid:03X} ({codec.name}): DLC ' + str(len(data))"
           f" + ' but {n} expected', {fid})",
           "        v = from_bytes(data, 'little')",
           f"        return {{{fields}}}"]
    return "\n".join(["def _factory(codec):", "    sat = codec._saturate",
                      "    from_bytes = int.from_bytes",
                      f"    KNOWN = frozenset({codec.signal_names!r})"]
                     + enc + dec + ["    return encode, decode", ""])


def _compile(codec: Codec, message: Any) -> tuple[Callable[..., bytes], Callable[[bytes], dict]]:
    src = generate_source(codec, message)
    namespace: dict[str, Any] = {"FrameError": FrameError, **e2e.crc_namespace()}
    exec(compile(src, f"<codec {codec.name} 0x{codec.frame_id:03X}>", "exec"), namespace)
    return namespace["_factory"](codec)
