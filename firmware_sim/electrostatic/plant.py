"""The electrostatic microactuator plant: pure dynamics and a per-tick RK4 stepper.

Model (paper eqs. (1)-(5), docs/models.md section 3), integrated in the scaled form of
the paper's eq. (6): x1 = x / g0n, v1 = dx1/dtau, tau = w0n t, where g0n, w0n are
the NOMINAL gap and natural frequency (the rig's fixed time scale).  With the true
(possibly spread) parameters:

    x1'' = -ck (x1 - cg) - cd (1/x1^3 + 1/(2 cg - x1)^3) x1'
           + ce (Vb^2 / (2 cg - x1)^2 - Va^2 / x1^2) + f

ck = k/(m w0n^2), cg = g0/g0n, cd = xi/(2 m w0n g0n^3), ce = eps A/(2 m w0n^2 g0n^3),
f a scaled disturbance force.  Time scale: one 1 ms tick is dtau = 1e-2 of model
time, i.e. 1e-2 / 7.25e4 rad/s = 1.38e-7 s of the device's physical time: the
emulation runs in SLOW MOTION by a factor of about 7,250.

Stiffness: the squeeze-film damping grows as 1/x^3 near an electrode and the
electrostatic stiffness as V^2/x^3, so the stepper picks its number of RK4
sub-steps per tick from the local rate (h * rate <= 0.25).  Contact (x <= d or
x >= 2 g0 - d) stops the plate at that electrode: the stepper reports it and
the device latches it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

from firmware_sim.electrostatic.params import NOMINAL, ElectrostaticParams

try:  # the same stepper in C (firmware_sim/electrostatic/_stepper.c), bit for bit; optional
    from firmware_sim.electrostatic._stepper import Stepper as _CStepper
except ImportError:
    _CStepper = None

MAX_SUBSTEPS = 64
RATE_STEP = 0.25  # h * (local rate) per RK4 sub-step: well inside RK4's stability, error ~1e-6 per step


@dataclass(frozen=True)
class Coefficients:
    """The scaled model's coefficients for true parameters ``p`` on the nominal scale."""

    ck: float
    cg: float
    cd: float
    ce: float
    lo: float  # contact with the top electrode: x1 <= lo
    hi: float  # contact with the bottom electrode: x1 >= hi

    @classmethod
    def of(cls, p: ElectrostaticParams, scale: ElectrostaticParams = NOMINAL) -> "Coefficients":
        g0n, w0n = scale.g0, scale.w0
        return cls(ck=p.k / (p.m * w0n ** 2), cg=p.g0 / g0n,
                   cd=p.xi / (2.0 * p.m * w0n * g0n ** 3),
                   ce=p.eps * p.area / (2.0 * p.m * w0n ** 2 * g0n ** 3),
                   lo=p.d / g0n, hi=(2.0 * p.g0 - p.d) / g0n)


def dynamics(t: float, x: Sequence[float], u: Sequence[float], p: ElectrostaticParams,
             scale: ElectrostaticParams = NOMINAL, force: float = 0.0) -> list[float]:
    """d[x1, v1]/dtau for voltages ``u = (Va, Vb)`` (pure; for solve_ivp and tests)."""
    c = Coefficients.of(p, scale)
    x1, v1 = x[0], x[1]
    xb = 2.0 * c.cg - x1
    acc = (-c.ck * (x1 - c.cg) - c.cd * (1.0 / x1 ** 3 + 1.0 / xb ** 3) * v1
           + c.ce * (u[1] ** 2 / xb ** 2 - u[0] ** 2 / x1 ** 2) + force)
    return [v1, acc]


class Stepper:
    """Advances (x1, v1) by one tick of ``dt`` model time with voltages held (pure floats).

    ``compiled``: :meth:`step` runs in C where the extension is built (the same bits and
    errors; see ``_stepper.c``), else in Python.  :attr:`compiled` says which one runs.
    """

    def __init__(self, coefficients: Coefficients, dt: float, *, compiled: bool = True) -> None:
        self._coefficients = coefficients
        self._dt = dt
        self._c = None
        if compiled and _CStepper is not None:
            c = coefficients
            self._c = _CStepper((c.ck, c.cg, c.cd, c.ce, c.lo, c.hi), dt, MAX_SUBSTEPS, RATE_STEP)
            self.step = self._c.step  # type: ignore[method-assign]  # no Python frame per tick

    @property
    def c(self) -> Coefficients:
        """The coefficients (read-only: the C stepper holds a copy)."""
        return self._coefficients

    @property
    def dt(self) -> float:
        """The tick in model time (read-only, as :attr:`c`)."""
        return self._dt

    @property
    def compiled(self) -> bool:
        """True when the C stepper runs."""
        return self._c is not None

    def substeps(self, x1: float, va2: float, vb2: float) -> int:
        """RK4 sub-steps for the local rate: damping plus electrostatic and spring stiffness."""
        c = self.c
        ia, ib = 1.0 / x1, 1.0 / (2.0 * c.cg - x1)
        ia3, ib3 = ia * ia * ia, ib * ib * ib
        rate = c.cd * (ia3 + ib3) + math.sqrt(c.ck + 2.0 * c.ce * (va2 * ia3 + vb2 * ib3))
        return min(MAX_SUBSTEPS, 1 + int(self.dt * rate / RATE_STEP))

    def step(self, x1: float, v1: float, va: float, vb: float,
             force: float = 0.0) -> tuple[float, float, int]:
        """One tick; returns (x1, v1, contact) with contact -1 top, +1 bottom, 0 none."""
        c = self.c
        ck, cg, cd, ce, lo, hi = c.ck, c.cg, c.cd, c.ce, c.lo, c.hi
        g2 = 2.0 * cg
        a2, b2 = ce * va * va, ce * vb * vb
        off = ck * cg + force

        def acc(x: float, v: float) -> float:
            ia = 1.0 / x
            ib = 1.0 / (g2 - x)
            ia2, ib2 = ia * ia, ib * ib
            return off - ck * x - cd * (ia2 * ia + ib2 * ib) * v + b2 * ib2 - a2 * ia2

        n = self.substeps(x1, va * va, vb * vb)
        h = self.dt / n
        hh = 0.5 * h
        for _ in range(n):
            k1v = acc(x1, v1)
            x2, v2 = x1 + hh * v1, v1 + hh * k1v
            if not lo < x2 < hi:
                return self._contact(x2)
            k2v = acc(x2, v2)
            x3, v3 = x1 + hh * v2, v1 + hh * k2v
            if not lo < x3 < hi:
                return self._contact(x3)
            k3v = acc(x3, v3)
            x4, v4 = x1 + h * v3, v1 + h * k3v
            if not lo < x4 < hi:
                return self._contact(x4)
            k4v = acc(x4, v4)
            x1 += h / 6.0 * (v1 + 2.0 * v2 + 2.0 * v3 + v4)
            v1 += h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
            if not lo < x1 < hi:
                return self._contact(x1)
        return x1, v1, 0

    def _contact(self, x: float) -> tuple[float, float, int]:
        """The plate stops at the electrode it reached (its insulating layer)."""
        if x <= self.c.lo:
            return self.c.lo, 0.0, -1
        return self.c.hi, 0.0, 1
