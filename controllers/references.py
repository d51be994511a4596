"""Reference generators for the papers' tasks: pure functions of time.

Every reference is a callable ``ref(t) -> (r, r', r'', r''')``: the value and
its first three time derivatives, in the device's model time and units.
Backstepping laws use the derivatives; laws that estimate them (a tracking
differentiator) use ``r`` alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

RefSample = tuple[float, float, float, float]
Reference = Callable[[float], RefSample]


@dataclass(frozen=True)
class Sine:
    """``offset + amplitude * sin(omega * t + phase)``."""

    offset: float
    amplitude: float
    omega: float
    phase: float = 0.0

    def __post_init__(self) -> None:
        # the derivatives' factors, each as the sample writes it: a w, -a w w, -a w**3
        a, w = self.amplitude, self.omega
        object.__setattr__(self, "_k", (a * w, -a * w * w, -a * w ** 3))

    def __call__(self, t: float) -> RefSample:
        x = self.omega * t + self.phase
        s, c = math.sin(x), math.cos(x)
        k1, k2, k3 = self._k
        return (self.offset + self.amplitude * s, k1 * c, k2 * s, k3 * c)


@dataclass(frozen=True)
class Square:
    """A square wave ``offset +- amplitude`` of frequency ``freq`` (derivatives zero).

    It starts high; edges are ideal, as on the paper's rig (test 3).
    """

    offset: float
    amplitude: float
    freq: float

    def __call__(self, t: float) -> RefSample:
        high = (t * self.freq) % 1.0 < 0.5
        return (self.offset + (self.amplitude if high else -self.amplitude), 0.0, 0.0, 0.0)


def _quintic(s: float) -> tuple[float, float, float, float]:
    """The smooth step 10s^3 - 15s^4 + 6s^5 on [0, 1] and its derivatives in s."""
    if s <= 0.0:
        return (0.0, 0.0, 0.0, 0.0)
    if s >= 1.0:
        return (1.0, 0.0, 0.0, 0.0)
    return (s ** 3 * (10 - 15 * s + 6 * s * s),
            30 * s * s * (1 - s) ** 2,
            60 * s * (1 - s) * (1 - 2 * s),
            60 * (1 - 6 * s + 6 * s * s))


@dataclass(frozen=True)
class SetPoints:
    """Hold ``start``, then move to each set point in turn by a quintic transition.

    Each segment lasts ``hold`` model-time units; its first ``transition`` units
    are the smooth move from the previous value.
    """

    start: float
    points: Sequence[float]
    hold: float
    transition: float

    def __call__(self, t: float) -> RefSample:
        i = min(int(t // self.hold), len(self.points) - 1) if t > 0 else 0
        prev = self.start if i == 0 else self.points[i - 1]
        step = self.points[i] - prev
        s, ds, dds, ddds = _quintic((t - i * self.hold) / self.transition)
        T = self.transition
        return (prev + step * s, step * ds / T, step * dds / T ** 2, step * ddds / T ** 3)

    @property
    def duration(self) -> float:
        return self.hold * len(self.points)


@dataclass(frozen=True)
class Constant:
    value: float

    def __call__(self, t: float) -> RefSample:
        return (self.value, 0.0, 0.0, 0.0)
