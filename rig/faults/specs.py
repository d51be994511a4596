"""Fault injection: what a misbehaving bus or node does to frames, seeded.

One :class:`FaultInjector` decides, per frame, what happens to it (dropped,
delayed, duplicated, bit-flipped, held back to be reordered) and generates
frames of its own (a babbling node); a node in bus-off sends nothing for a
while.  The same injector serves the lockstep link, the wrapper around any
python-can bus (:mod:`rig.faults.bus`) and the embedded bus, so a fault
campaign means the same thing on every bus.

Specs come from CLI flags (``--fault drop:ids=0x181,rate=0.01``) or a TOML
scenario file (``[[fault]]`` tables with the same keys).
"""

from __future__ import annotations

import math
import random
import tomllib
from dataclasses import dataclass, field, fields, replace
from enum import Enum
from pathlib import Path
from typing import Iterable, Mapping

import can

from rig.errors import ConfigError


class FaultKind(str, Enum):
    DROP = "drop"
    DELAY = "delay"
    DUPLICATE = "duplicate"
    CORRUPT = "corrupt"
    REORDER = "reorder"
    BABBLE = "babble"
    BUS_OFF = "bus-off"


class SensorFaultKind(str, Enum):
    """Faults inside the board's sensors (firmware_sim.sensor_faults injects them); a fault
    file holds both kinds, so its reader knows both names."""

    STUCK = "stuck"
    BIAS = "bias"
    NOISE = "noise"


SENSOR_KINDS = frozenset(k.value for k in SensorFaultKind)


@dataclass(frozen=True)
class FaultSpec:
    """One fault: what, on which frames, how often, when.

    ``ids`` empty means every frame.  Times are seconds of bus time since the
    start of the run.  ``rate`` is the probability per matching frame (for
    ``babble``: frames per second).
    """

    kind: FaultKind
    ids: frozenset[int] = frozenset()
    rate: float = 1.0
    start: float = 0.0
    end: float = math.inf
    delay: float = 0.002      # delay: seconds held back
    bits: int = 1             # corrupt: bits flipped
    babble_id: int = 0x001    # babble: the flooding ID (high priority)
    babble_dlc: int = 8

    def __post_init__(self) -> None:
        for name in ("rate", "start", "delay"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"{self.kind.value}: {name} must be a finite number, got {getattr(self, name)}")
        if math.isnan(self.end):
            raise ConfigError(f"{self.kind.value}: end must be a number (or absent: no end), got nan")
        if self.kind == FaultKind.BABBLE:
            if not 0 < self.rate <= 20000:
                raise ConfigError(f"babble rate must be 0 < frames/s <= 20000, got {self.rate}")
        elif not 0.0 <= self.rate <= 1.0:
            raise ConfigError(f"{self.kind.value}: rate is a probability 0..1, got {self.rate}")
        if self.end < self.start:
            raise ConfigError(f"{self.kind.value}: end {self.end} before start {self.start}")
        if self.delay < 0 or self.bits < 1:
            raise ConfigError(f"{self.kind.value}: delay must be >= 0 and bits >= 1")
        if not 0 <= self.babble_id <= 0x7FF or not 0 <= self.babble_dlc <= 8:
            raise ConfigError(f"babble: id 0..0x7FF and dlc 0..8, got {self.babble_id:#x}/{self.babble_dlc}")

    def active(self, t: float) -> bool:
        return self.start <= t < self.end

    def matches(self, msg: can.Message) -> bool:
        return not self.ids or msg.arbitration_id in self.ids


_INT_KEYS = {"bits", "babble_id", "babble_dlc"}
_FLOAT_KEYS = {"rate", "start", "end", "delay"}


def _parse_int(text: str, key: str) -> int:
    try:
        return int(str(text), 0)
    except ValueError:
        raise ConfigError(f"fault option {key}: not an integer: {text!r}") from None


def spec_from_mapping(m: Mapping[str, object], device_ids: Mapping[str, Iterable[int]] | None = None) -> FaultSpec:
    """Build a spec from a TOML table or parsed flag; ``device`` names expand to its IDs."""
    data = dict(m)
    try:
        kind = FaultKind(str(data.pop("kind")))
    except KeyError:
        raise ConfigError("a fault needs a kind: " + ", ".join(k.value for k in FaultKind)) from None
    except ValueError:
        raise ConfigError(f"unknown fault kind {m.get('kind')!r}: choose one of "
                          + ", ".join(k.value for k in FaultKind)) from None
    known = {f.name for f in fields(FaultSpec)} | {"device"}
    unknown = set(data) - known
    if unknown:
        raise ConfigError(f"unknown fault option(s) {', '.join(sorted(unknown))} for {kind.value}; "
                          f"known: {', '.join(sorted(known - {'kind'}))}")
    kwargs: dict = {}
    ids: set[int] = set()
    raw_ids = data.pop("ids", ())
    if isinstance(raw_ids, (str, int)):
        raw_ids = [raw_ids] if isinstance(raw_ids, int) else [x for x in str(raw_ids).split("+") if x]
    ids.update(_parse_int(x, "ids") for x in raw_ids)  # type: ignore[union-attr]
    device = data.pop("device", None)
    if device is not None:
        if not device_ids or device not in device_ids:
            raise ConfigError(f"fault on unknown device {device!r}")
        ids.update(device_ids[str(device)])
    for key, value in data.items():
        if key in _INT_KEYS:
            kwargs[key] = _parse_int(value, key)  # type: ignore[arg-type]
        elif key in _FLOAT_KEYS:
            try:
                kwargs[key] = float(value)  # type: ignore[arg-type]
            except (TypeError, ValueError):
                raise ConfigError(f"fault option {key}: not a number: {value!r}") from None
    return FaultSpec(kind=kind, ids=frozenset(ids), **kwargs)


def flag_mapping(text: str, what: str = "fault") -> dict[str, object]:
    """``KIND[:key=value,...]`` as ``{"kind": KIND, key: value, ...}`` (values as strings)."""
    kind, _, rest = text.partition(":")
    m: dict[str, object] = {"kind": kind.strip()}
    for item in filter(None, (x.strip() for x in rest.split(","))):
        key, eq, value = item.partition("=")
        if not eq:
            raise ConfigError(f"{what} option {item!r} in {text!r} is not key=value")
        m[key.strip().replace("-", "_")] = value.strip()
    return m


def parse_fault_flag(text: str, device_ids: Mapping[str, Iterable[int]] | None = None) -> FaultSpec:
    """``KIND[:key=value,key=value]``, e.g. ``drop:ids=0x181,rate=0.01,start=2``."""
    return spec_from_mapping(flag_mapping(text), device_ids)


def read_fault_tables(path: Path) -> list:
    """The ``[[fault]]`` tables of a TOML fault file (bus and sensor faults alike)."""
    try:
        doc = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(f"cannot read fault file {path}: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"fault file {path} is not a TOML text file: byte 0x{exc.object[exc.start]:02x} "
                          f"at offset {exc.start} is not UTF-8") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"fault file {path} is not valid TOML: {exc}") from exc
    unknown = set(doc) - {"fault", "seed"}
    if unknown:
        raise ConfigError(f"fault file {path}: unknown section(s) {', '.join(sorted(unknown))}")
    tables = doc.get("fault", [])
    if not isinstance(tables, list):
        raise ConfigError(f"fault file {path}: use [[fault]] tables")
    return tables


def load_fault_file(path: Path, device_ids: Mapping[str, Iterable[int]] | None = None) -> list[FaultSpec]:
    """The bus faults of a TOML file of ``[[fault]]`` tables."""
    tables = read_fault_tables(path)
    return [spec_from_mapping(t, device_ids) for t in tables
            if not (isinstance(t, dict) and t.get("kind") in SENSOR_KINDS)]


@dataclass
class Injected:
    """One injected fault, for the events channel and the campaign's counts."""

    t: float
    kind: FaultKind
    frame_id: int
    detail: str = ""


@dataclass
class FaultInjector:
    """Applies specs to frames; deterministic for a seed."""

    specs: list[FaultSpec]
    seed: int = 0
    log: list[Injected] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._rng = random.Random(self.seed)
        self._held: dict[object, list[can.Message]] = {}  # reorder: per stream, waiting for the next frame
        self._babble_next: dict[int, int] = {}

    def _note(self, t: float, kind: FaultKind, frame_id: int, detail: str = "") -> None:
        self.log.append(Injected(t, kind, frame_id, detail))

    def process(self, msg: can.Message, t: float, stream: object = None) -> list[tuple[float, can.Message]]:
        """What becomes of ``msg`` sent at ``t``: (release time, frame) pairs, maybe none.

        ``stream`` names the path the frame takes (e.g. the direction in lockstep): a
        reordered frame is released behind the next frame of the same stream.
        """
        out: list[tuple[float, can.Message]] = []
        release = t
        frame = msg
        duplicate = False
        for spec in self.specs:
            if spec.kind == FaultKind.BABBLE or not spec.active(t) or not spec.matches(frame):
                continue
            if spec.kind == FaultKind.BUS_OFF:
                self._note(t, spec.kind, frame.arbitration_id, "node bus-off: frame not sent")
                return []
            if self._rng.random() >= spec.rate:
                continue
            if spec.kind == FaultKind.DROP:
                self._note(t, spec.kind, frame.arbitration_id)
                return []
            if spec.kind == FaultKind.DELAY:
                release += spec.delay
                self._note(t, spec.kind, frame.arbitration_id, f"{spec.delay * 1e3:g} ms")
            elif spec.kind == FaultKind.DUPLICATE:
                duplicate = True
                self._note(t, spec.kind, frame.arbitration_id)
            elif spec.kind == FaultKind.CORRUPT and frame.dlc:
                frame = self._flip(frame, spec.bits)
                self._note(t, spec.kind, frame.arbitration_id, f"{spec.bits} bit(s)")
            elif spec.kind == FaultKind.REORDER:
                self._held.setdefault(stream, []).append(frame)
                self._note(t, spec.kind, frame.arbitration_id, "held behind the next frame")
                return []
        out.append((release, frame))
        if duplicate:
            out.append((release, _copy(frame)))
        held = self._held.pop(stream, None)
        if held:
            out.extend((release, late) for late in held)
        return out

    def _flip(self, msg: can.Message, bits: int) -> can.Message:
        data = bytearray(msg.data)
        for pos in self._rng.sample(range(len(data) * 8), min(bits, len(data) * 8)):
            data[pos // 8] ^= 1 << (pos % 8)
        return _copy(msg, bytes(data))

    def babble(self, t: float) -> list[can.Message]:
        """Frames a babbling node puts on the bus up to time ``t`` (inclusive)."""
        out: list[can.Message] = []
        for i, spec in enumerate(self.specs):
            if spec.kind != FaultKind.BABBLE or t < spec.start:
                continue
            n = self._babble_next.get(i, 0)  # frames sent so far: times start + n / rate
            while True:
                when = spec.start + n / spec.rate
                if when > t or when >= spec.end:
                    break
                data = bytes(self._rng.getrandbits(8) for _ in range(spec.babble_dlc))
                out.append(can.Message(arbitration_id=spec.babble_id, data=data,
                                       is_extended_id=False, timestamp=when))
                self._note(when, spec.kind, spec.babble_id)
                n += 1
            self._babble_next[i] = n
        return out

    def counts(self) -> dict[str, int]:
        c: dict[str, int] = {}
        for item in self.log:
            c[item.kind.value] = c.get(item.kind.value, 0) + 1
        return c


def _copy(msg: can.Message, data: bytes | None = None) -> can.Message:
    return can.Message(arbitration_id=msg.arbitration_id, data=msg.data if data is None else data,
                       is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                       is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch, dlc=msg.dlc,
                       timestamp=msg.timestamp, channel=msg.channel)


def with_window(spec: FaultSpec, start: float, end: float) -> FaultSpec:
    return replace(spec, start=start, end=end)
