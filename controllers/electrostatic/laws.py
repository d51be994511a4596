"""Adaptive barrier-Lyapunov backstepping laws of Tee, Ge, Tay (IEEE TCST 2009).

The laws work in the paper's scaled model (x1 = x/g0, tau = w0 t, g0 and w0 the
NOMINAL design constants), with an aggregate input v (docs/models.md's u at the
nominal input gain b0, see :mod:`controllers.electrostatic`):

    x1' = x2,   x2' = -a1 (x1 - 1) - a2 D(x1) x2 + beta v,   D(x) = 1/x^3 + 1/(2 - x)^3

a1, a2, beta are the unknown parameters (1, ~0.5, 1 nominally).  The text of the
paper lost nearly every equation; what is used here is RE-DERIVED from the
Lyapunov steps the text keeps, and each place says so.

Barrier (eq. 16, p = 1): V1 = q/2 log(kb^2/(kb^2 - z1^2)) + (1-q)/2 log(ka^2/(ka^2 - z1^2)),
q = 1 for z1 > 0.  W = dV1/dz1 = z1/(K - z1^2), K = kb^2 or ka^2 by the sign of z1.
The quadratic contrast replaces V1 by z1^2/(2K): W = z1/K; everything else equal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

Limits = Callable[[float], tuple[float, float]]
FLOOR = 1e-3  # K - z1^2 never below FLOOR*K: past the barrier (possible between samples) W stays finite


@dataclass(frozen=True)
class Gains:
    """Design constants (the paper's were lost: [rec], chosen for the 1e-2 tick, see module doc)."""

    c0: float = 1.0        # linear part of the virtual control (0 = the paper's cube alone; see Barrier)
    c1: float = 1.0        # virtual control gain on the z1-cubed term (Remark 2)
    c2: float = 10.0       # z2 gain (c2 dt = 0.1 at the tick)
    gamma: float = 1.0     # adaptation gain (Gamma = gamma I); the adapter uses 10 for full state
    gamma_rho: float = 1.0  # output feedback: gain of the 1/beta estimate
    ko1: float = 6.0       # output feedback: K-filter gains, A0 = [[-ko1, 1], [-ko2, 0]]
    ko2: float = 9.0
    lowpass: float = 0.0   # noise variant: time constant of 1/(T s + 1) on y (tau units), 0 = off
    margin: float = 0.0    # noise variant: safety margin delta of eq. (54)
    estimate_error: float = 0.3  # initial estimates (1 +- e) x nominal: "unknown parameters"
    ka: float = 0.5        # barrier limits before eq. (54): ka = yd_min - d/g0, kb = 2 - d/g0 - yd_max
    kb: float = 0.5


class Barrier:
    """The asymmetric log barrier (``kind="blf"``) or its quadratic contrast (``"quad"``)."""

    def __init__(self, ka: float, kb: float, kind: str) -> None:
        if not (ka > 0.0 and kb > 0.0):
            raise ValueError(f"electrostatic barrier limits ka={ka!r}, kb={kb!r}: both must be > 0 "
                             "(narrowed by the margin, eq. 54)")
        if kind not in ("blf", "quad"):
            raise ValueError(f"electrostatic barrier kind {kind!r}: expected 'blf' or 'quad'")
        self.ka2, self.kb2, self.s = ka * ka, kb * kb, 1.0 if kind == "blf" else 0.0

    def terms(self, z1: float) -> tuple[float, float, float]:
        """(W, g, g') at z1: W = dV1/dz1, g = (K - s z1^2) z1^3 and its derivative.

        The virtual control is alpha = yd' - c1 g(z1): RE-DERIVED from Remark 2 (it holds
        z1 cubed so that d alpha/d z1 = -c1 (3 K z1^2 - 5 s z1^4) is continuous at z1 = 0
        although K jumps there); then W * (alpha - yd') = -c1 z1^4.  With the cube alone
        z1 converges only like 1/sqrt(t) and the adaptation (driven by z2 ~ z1^3) stalls, so
        the laws add a linear term: alpha = yd' - c0 z1 - c1 g(z1) (smooth, free of K, so
        Remark 2 still holds), adding -c0 z1 W = -c0 z1^2/(K - z1^2) <= 0 to V1'.  [choice]
        """
        big = self.kb2 if z1 > 0.0 else self.ka2
        z2 = z1 * z1
        den = max(big - self.s * z2, FLOOR * big)
        return z1 / den, den * z2 * z1, (3.0 * big - 5.0 * self.s * z2) * z2


def damping_shape(y: float) -> float:
    """D(x1) = 1/x1^3 + 1/(2 - x1)^3: the squeeze-film shape of eq. (5), scaled."""
    return 1.0 / y ** 3 + 1.0 / (2.0 - y) ** 3


class _Law:
    """Shared: gains, barrier, the optional low-pass filter, output limits."""

    kind = "blf"

    def __init__(self, gains: Gains, nominal: Sequence[float], limits: Limits | None = None) -> None:
        self.gains = gains
        self.nominal = tuple(nominal)  # nominal (a1, a2, beta) the engineer knows
        self.limits = limits
        self.barrier = Barrier(gains.ka - gains.margin, gains.kb - gains.margin, self.kind)
        self.reset()

    def reset(self) -> None:
        self._yf: float | None = None
        self.last: dict[str, float] = {}

    def _initial(self, values: Sequence[float]) -> list[float]:
        """Estimates 30 % off: alternately (1 + e) and (1 - e) times the nominal values."""
        e = self.gains.estimate_error
        return [x * (1.0 + e if i % 2 == 0 else 1.0 - e) for i, x in enumerate(values)]

    def _filter(self, y: float, dt: float) -> float:
        """Noise variant (section VI-C): y through 1/(T s + 1), exact for y held over a tick."""
        T = self.gains.lowpass
        if T <= 0.0:
            return y
        if self._yf is None:
            self._yf = y
        else:
            self._yf += (1.0 - math.exp(-dt / T)) * (y - self._yf)
        return self._yf

    def _clip(self, v: float, y: float) -> float:
        if self.limits is None:
            return v
        lo, hi = self.limits(y)
        return min(max(v, lo), hi)


class BlfFullState(_Law):
    """Full-state feedback adaptive backstepping, eqs. (16)-(26), with the barrier V1.

    Unknown theta = (a1/beta, a2/beta, 1/beta); V2 = V1 + z2^2/(2 beta) + |theta~|^2/(2 gamma).
    RE-DERIVED: z2' = beta (v + theta.phi), phi = (-(x1 - 1), -D x2, -alpha'), so
    v = -c2 z2 - W - theta^.phi (22) and theta^' = gamma phi z2 (25) give
    V' = -c1 z1^4 - c2 z2^2 (26).  Discretised: v held over the tick (ZOH), estimates
    by explicit Euler (c2 beta dt = 0.05 and gamma dt = 0.01: well inside stability).
    """

    def reset(self) -> None:
        super().reset()
        a1, a2, beta = self.nominal
        self.theta = self._initial((a1 / beta, a2 / beta, 1.0 / beta))

    def step(self, measurement: Sequence[float], reference_sample: Sequence[float], dt: float) -> float:
        """(x1, x2) measured, (yd, yd', yd'', yd''') -> v (clipped to the limits)."""
        g = self.gains
        y = self._filter(measurement[0], dt)
        x2 = measurement[1]
        yd, dyd, ddyd = reference_sample[0], reference_sample[1], reference_sample[2]
        z1 = y - yd
        w, gz, dgz = self.barrier.terms(z1)
        alpha = dyd - g.c0 * z1 - g.c1 * gz
        dalpha = ddyd - (g.c0 + g.c1 * dgz) * (x2 - dyd)
        z2 = x2 - alpha
        phi = (1.0 - y, -damping_shape(y) * x2, -dalpha)
        th = self.theta
        v = self._clip(-g.c2 * z2 - w - (th[0] * phi[0] + th[1] * phi[1] + th[2] * phi[2]), y)
        rate = g.gamma * z2 * dt
        self.theta = [th[i] + rate * phi[i] for i in range(3)]
        self.last = {"yd": yd, "y": y, "z1": z1, "z2": z2, "v": v,
                     "theta1": th[0], "theta2": th[1], "theta3": th[2]}
        return v


class QuadFullState(BlfFullState):
    """The full-state law with the barrier replaced by the quadratic z1^2/(2K): the contrast."""

    kind = "quad"
