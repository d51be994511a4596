"""Sensor faults inside the device: a stuck value, a bias, a noise burst; seeded.

:class:`FaultySensors` wraps any Device (the board without its bus) and
changes what its ``sense()`` returns for one signal in a time window (seconds
of device ticks, 1 ms each, counted by ``step()``).  It only injects: the
detection is the firmware's own plausibility check on every sample
(:mod:`firmware_sim.plausibility`), which knows nothing of the injection.  A
bias is not detectable by one sensor alone; it shows as a tracking offset
(docs/faults.md).

Flags: ``stuck:signal=Position,start=2,end=3``, ``bias:signal=Gap,value=1e-8``,
``noise:signal=PosX,value=0.05,start=1,end=1.2`` (value: bias or noise sd).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

from rig.states import TICK_S
from rig.errors import ConfigError
from rig.faults.specs import SENSOR_KINDS, SensorFaultKind, flag_mapping, read_fault_tables
from rig.states import FaultCode

FAULT_SENSOR = FaultCode.SENSOR


@dataclass(frozen=True)
class SensorFault:
    """One sensor fault: ``kind`` on ``signal`` during [start, end) seconds."""

    kind: SensorFaultKind
    signal: str
    start: float = 0.0
    end: float = math.inf
    value: float = 0.0  # bias: added; noise: standard deviation; stuck: unused

    def __post_init__(self) -> None:
        if not self.signal:
            raise ConfigError(f"sensor fault {self.kind.value}: needs signal=NAME")
        if not (self.start >= 0 and self.end > self.start):
            raise ConfigError(f"sensor fault {self.kind.value}: window start={self.start} "
                              f"end={self.end} must have 0 <= start < end")
        if not math.isfinite(self.value) or (self.kind == SensorFaultKind.NOISE and self.value <= 0):
            raise ConfigError(f"sensor fault {self.kind.value}: value={self.value} "
                              f"(noise needs a standard deviation > 0)")


def is_sensor_fault(text: str) -> bool:
    """Whether a ``--fault`` flag names a sensor fault (else a bus fault)."""
    return text.partition(":")[0].strip() in SENSOR_KINDS


def sensor_fault_from_mapping(m: Mapping[str, Any]) -> SensorFault:
    data = dict(m)
    try:
        kind = SensorFaultKind(str(data.pop("kind")))
    except (KeyError, ValueError):
        raise ConfigError(f"sensor fault kind {m.get('kind')!r}: choose one of "
                          f"{', '.join(sorted(SENSOR_KINDS))}") from None
    unknown = set(data) - {"signal", "start", "end", "value"}
    if unknown:
        raise ConfigError(f"unknown sensor fault option(s) {', '.join(sorted(unknown))} for "
                          f"{kind.value}; known: signal, start, end, value")
    numbers: dict[str, float] = {}
    for key in ("start", "end", "value"):
        if key in data:
            try:
                numbers[key] = float(data[key])
            except (TypeError, ValueError):
                raise ConfigError(f"sensor fault option {key}: not a number: {data[key]!r}") from None
    return SensorFault(kind, str(data.get("signal", "")), **numbers)


def parse_sensor_fault(text: str) -> SensorFault:
    """``KIND:signal=NAME[,start=S,end=E,value=V]``."""
    return sensor_fault_from_mapping(flag_mapping(text, "sensor fault"))


def load_sensor_faults(path: Path) -> list[SensorFault]:
    """The sensor-fault ``[[fault]]`` tables of a fault file (bus faults are rig.faults.specs')."""
    return [sensor_fault_from_mapping(t) for t in read_fault_tables(path)
            if isinstance(t, dict) and t.get("kind") in SENSOR_KINDS]


def check_sensor_signals(faults: Iterable[SensorFault], device: str, signals: Iterable[str]) -> None:
    """ConfigError for a fault on a signal the board does not sense (checked before anything starts)."""
    known = list(signals)
    for f in faults:
        if f.signal not in known:
            raise ConfigError(f"sensor fault {f.kind.value} on {f.signal!r}: the {device} board "
                              f"senses {', '.join(known)}")


class FaultySensors:
    """``device`` with sensor faults injected; every other attribute is the device's.

    Args:
        device: any Device.
        faults: the sensor faults; each ``signal`` must be one ``sense()`` returns.
        seed: of the noise bursts.
    """

    def __init__(self, device: Any, faults: Iterable[SensorFault], *,
                 seed: int = 0) -> None:
        self._device = device
        self.faults = list(faults)
        self._rng = random.Random(seed ^ 0x5E45)
        self._steps = 0
        self._stuck: dict[int, float] = {}  # fault index -> the frozen value
        self.injected: dict[str, int] = {k.value: 0 for k in SensorFaultKind}  # samples altered

    def __getattr__(self, name: str) -> Any:
        return getattr(self._device, name)

    @property
    def t(self) -> float:
        return self._steps * TICK_S

    def step(self) -> None:
        self._device.step()
        self._steps += 1

    def reset(self) -> None:
        self._device.reset()

    def sense(self) -> dict[str, float]:
        values = self._device.sense()
        t = self.t
        for i, f in enumerate(self.faults):
            if f.signal not in values:
                raise ConfigError(f"sensor fault on {f.signal!r}: the {self._device.name} board "
                                  f"senses {', '.join(values)}")
            if not f.start <= t < f.end:
                self._stuck.pop(i, None)
                continue
            self.injected[f.kind.value] += 1
            if f.kind == SensorFaultKind.STUCK:
                values[f.signal] = self._stuck.setdefault(i, values[f.signal])
            elif f.kind == SensorFaultKind.BIAS:
                values[f.signal] += f.value
            else:
                values[f.signal] += self._rng.gauss(0.0, f.value)
        return values

