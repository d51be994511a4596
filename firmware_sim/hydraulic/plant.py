"""Plant of the servo valve board: valve-controlled single-rod cylinder (docs/models.md section 1).

Time scale: physical seconds.  One 1 ms tick of the rig advances the model by 1e-3 s,
so the slow-motion factor is 1 (the emulation runs in real time).

State ``x = (xp, vp, P1, P2, xv, xvd)``: piston position from the retracted end (m),
velocity (m/s), cap-side and rod-side chamber pressures (Pa), normalised spool position
(-1..1) and its rate (1/s).  Input ``u``: the spool command, -1..1.  ``fd``: an external
force against extension (N), held like ``u``.

    m dvp/dt   = A1 P1 - A2 P2 - b vp - Fc tanh(vp / vc) - F_load - fd        (3)
    Q1 = kq xv R1,  R1 = R(Ps - P1) if xv >= 0 else R(P1 - Pr)                    (4)
    Q2 = kq xv R2,  R2 = R(P2 - Pr) if xv >= 0 else R(Ps - P2)
    dP1/dt = beta / V1 ( Q1 - A1 vp - Ci (P1 - P2)),  V1 = Vh + A1 xp          (7)
    dP2/dt = beta / V2 (-Q2 + A2 vp + Ci (P1 - P2)),  V2 = Vh + A2 (L - xp)
    d2xv/dt2 = wv^2 (u - xv) - 2 zv wv dxv/dt

``R(dp) = dp / (dp^2 + dp_reg^2)^(1/4)`` is the orifice's sqrt, regularised near zero
pressure difference (smooth, odd, so a reversed pressure difference reverses the flow).
Limits: pressures stay within [Pr, Ps] (a rate pushing past a limit is cut); the
piston stops inelastically at 0 and L (position clamped, velocity zeroed, pressures
keep evolving).

The per-tick stepper integrates the spool exactly (it is linear and its input is held
over the tick) and the other four states by classical RK4 with ``substeps`` sub-steps
per tick (default 10, i.e. 1e-4 s: the hydraulic mode is ~527 rad/s at beta = 1.5e8 and
~1,054 rad/s at 6e8, so h * w <= 0.11).  It works on Python floats only, or in C where
the extension is built (the same operations in the same order: the same bits).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Callable, Sequence

from firmware_sim.hydraulic.params import HydraulicParams

try:  # the same stepper in C (firmware_sim/hydraulic/_stepper.c), bit for bit; optional
    from firmware_sim.hydraulic._stepper import Stepper as _CStepper
except ImportError:
    _CStepper = None

State = tuple[float, float, float, float, float, float]
Rates = Callable[[float, float, float, float, float, float], tuple[float, float, float, float]]


def equilibrium_pressures(p: HydraulicParams, force: float = 0.0) -> tuple[float, float]:
    """Chamber pressures at rest with a centred spool, balancing ``force`` (N) against extension.

    They are the null pressures of a zero-lapped valve: the pressure drops across the
    two metering lands are in the ratio (A1/A2)^2 that equal flow velocities demand,
    and A1 P1 - A2 P2 = force.
    """
    a = (p.A1 / p.A2) ** 2
    p2 = (p.A1 * (p.Ps + a * p.Pr) - force) / (p.A1 * a + p.A2)
    p1 = p.Ps - a * (p2 - p.Pr)
    return (min(max(p1, p.Pr), p.Ps), min(max(p2, p.Pr), p.Ps))


def initial_state(p: HydraulicParams, xp: float, force: float | None = None) -> State:
    """At rest at ``xp`` with a centred spool and the pressures holding ``force`` (default: the load)."""
    p1, p2 = equilibrium_pressures(p, p.F_load if force is None else force)
    return (min(max(xp, 0.0), p.L), 0.0, p1, p2, 0.0, 0.0)


def _rate_constants(p: HydraulicParams) -> tuple[float, ...]:
    """The constants of the rates, in the order both steppers (Python and C) take them."""
    return (p.m, p.A1, p.A2, p.b, p.Vh, p.beta, p.Ps, p.Pr, p.Ci, p.L, p.kq, p.dp_reg * p.dp_reg,
            p.Fc, p.v_coulomb, p.F_load)


@lru_cache(maxsize=64)
def make_rates(p: HydraulicParams) -> Rates:
    """The rates of (xp, vp, P1, P2) given the spool position: ``rates(xp, vp, P1, P2, xv, fd)``.

    One closure over the parameters, shared by :func:`dynamics` and the stepper.
    """
    m, A1, A2, b, Vh, beta, Ps, Pr, Ci, L, kq, d02, Fc, vc, F_load = _rate_constants(p)
    sqrt, tanh = math.sqrt, math.tanh

    def rates(xp: float, vp: float, P1: float, P2: float, xv: float,
              fd: float) -> tuple[float, float, float, float]:
        if xv >= 0.0:
            d1, d2 = Ps - P1, P2 - Pr
        else:
            d1, d2 = P1 - Pr, Ps - P2
        q = kq * xv
        Q1 = q * d1 / sqrt(sqrt(d1 * d1 + d02))
        Q2 = q * d2 / sqrt(sqrt(d2 * d2 + d02))
        leak = Ci * (P1 - P2)
        dP1 = beta / (Vh + A1 * xp) * (Q1 - A1 * vp - leak)
        dP2 = beta / (Vh + A2 * (L - xp)) * (A2 * vp + leak - Q2)
        if (P1 >= Ps and dP1 > 0.0) or (P1 <= Pr and dP1 < 0.0):
            dP1 = 0.0
        if (P2 >= Ps and dP2 > 0.0) or (P2 <= Pr and dP2 < 0.0):
            dP2 = 0.0
        force = A1 * P1 - A2 * P2 - b * vp - F_load - fd
        if Fc:
            force -= Fc * tanh(vp / vc)
        # At an end stop a force pushing into it is taken by the stop.
        if (xp <= 0.0 and vp <= 0.0 and force < 0.0) or (xp >= L and vp >= 0.0 and force > 0.0):
            return (vp, 0.0, dP1, dP2)
        return (vp, force / m, dP1, dP2)

    return rates


def dynamics(t: float, x: Sequence[float], u: float, p: HydraulicParams,
             fd: float = 0.0) -> list[float]:
    """Time derivative of the state ``x`` under the spool command ``u`` (pure; for solve_ivp).

    ``t`` is unused (the plant is time-invariant; inputs are held by the caller).
    """
    xp, vp, P1, P2, xv, xvd = x
    dxp, dvp, dP1, dP2 = make_rates(p)(xp, vp, P1, P2, xv, fd)
    return [dxp, dvp, dP1, dP2, xvd, p.wv * p.wv * (u - xv) - 2.0 * p.zv * p.wv * xvd]


def _expm2(a: tuple[float, float, float, float], h: float) -> tuple[float, float, float, float]:
    """exp(A h) of a 2x2 matrix A = (a11, a12, a21, a22): Taylor series with scaling and squaring."""
    norm = h * max(abs(a[0]) + abs(a[1]), abs(a[2]) + abs(a[3]))
    s = max(0, math.ceil(math.log2(norm / 0.25))) if norm > 0.25 else 0
    k = h / 2 ** s
    m = (k * a[0], k * a[1], k * a[2], k * a[3])
    e, term = [1.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 1.0]
    for n in range(1, 16):
        term = [(term[0] * m[0] + term[1] * m[2]) / n, (term[0] * m[1] + term[1] * m[3]) / n,
                (term[2] * m[0] + term[3] * m[2]) / n, (term[2] * m[1] + term[3] * m[3]) / n]
        e = [e[i] + term[i] for i in range(4)]
    for _ in range(s):
        e = [e[0] * e[0] + e[1] * e[2], e[0] * e[1] + e[1] * e[3],
             e[2] * e[0] + e[3] * e[2], e[2] * e[1] + e[3] * e[3]]
    return (e[0], e[1], e[2], e[3])


class HydraulicPlant:
    """Per-tick stepper: ``step(u, fd)`` advances the state by ``dt`` with ``u`` and ``fd`` held.

    ``compiled``: step in C where the extension is built (the same bits; see
    ``_stepper.c``), else in Python.  :attr:`compiled` says which one runs.
    """

    def __init__(self, params: HydraulicParams, dt: float = 1e-3, substeps: int = 10, *,
                 compiled: bool = True) -> None:
        if substeps < 1 or dt <= 0.0:
            raise ValueError(f"hydraulic stepper needs dt > 0 and substeps >= 1, got {dt!r}, {substeps!r}")
        self.params = params
        self.dt = dt
        self.substeps = substeps
        self._rates = make_rates(params)
        h = dt / substeps
        spool = (0.0, 1.0, -params.wv ** 2, -2.0 * params.zv * params.wv)
        self._half = _expm2(spool, h / 2)
        self._full = _expm2(spool, h)
        self._h = h
        self._c = (_CStepper(_rate_constants(params), (h, *self._half, *self._full), substeps)
                   if compiled and _CStepper is not None else None)
        self.x: State = initial_state(params, params.L / 2)

    @property
    def compiled(self) -> bool:
        """True when the C stepper runs."""
        return self._c is not None

    def reset(self, x: Sequence[float]) -> None:
        """Set the state (a 6-sequence, see the module docstring)."""
        if len(x) != 6:
            raise ValueError(f"hydraulic state needs 6 values, got {len(x)}")
        self.x = tuple(float(v) for v in x)  # type: ignore[assignment]

    def step(self, u: float, fd: float = 0.0) -> State:
        """Advance one tick; return the new state (also kept in ``self.x``)."""
        if self._c is not None:
            self.x = self._c.step(self.x, u, fd)
            return self.x
        rates, h = self._rates, self._h
        h2, h6 = 0.5 * h, h / 6.0
        a11, a12, a21, a22 = self._half
        b11, b12, b21, b22 = self._full
        p = self.params
        L, Ps, Pr = p.L, p.Ps, p.Pr
        xp, vp, P1, P2, xv, xvd = self.x
        y = xv - u  # spool deviation from its held target: linear, solved exactly
        for _ in range(self.substeps):
            xv_mid = u + a11 * y + a12 * xvd
            y, xvd = b11 * y + b12 * xvd, b21 * y + b22 * xvd
            xv_end = u + y
            k1 = rates(xp, vp, P1, P2, xv, fd)
            k2 = rates(xp + h2 * k1[0], vp + h2 * k1[1], P1 + h2 * k1[2], P2 + h2 * k1[3], xv_mid, fd)
            k3 = rates(xp + h2 * k2[0], vp + h2 * k2[1], P1 + h2 * k2[2], P2 + h2 * k2[3], xv_mid, fd)
            k4 = rates(xp + h * k3[0], vp + h * k3[1], P1 + h * k3[2], P2 + h * k3[3], xv_end, fd)
            xp += h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
            vp += h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
            P1 += h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2])
            P2 += h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3])
            xv = xv_end
            # Inelastic end stops; pressures bounded by return and supply.
            if xp <= 0.0:
                xp = 0.0
                if vp < 0.0:
                    vp = 0.0
            elif xp >= L:
                xp = L
                if vp > 0.0:
                    vp = 0.0
            P1 = Pr if P1 < Pr else (Ps if P1 > Ps else P1)
            P2 = Pr if P2 < Pr else (Ps if P2 > Ps else P2)
        self.x = (xp, vp, P1, P2, xv, xvd)
        return self.x
