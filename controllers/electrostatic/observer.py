"""Output feedback: adaptive observer backstepping with K-filters (paper eqs. 27-53).

RE-DERIVED (the text lost the equations; the steps it keeps are followed).
State change (27)-(30): zeta2 = x2 + a2 psi(x1), psi(x) = -1/(2x^2) + 1/(2(2-x)^2), psi' = D,
gives the parametric output-feedback form with y = x1 and theta = (a2, a1, beta):

    y' = zeta2 - a2 psi(y),   zeta2' = -a1 (y - 1) + beta v

Filters (31)-(33), A0 = [[-ko1, 1], [-ko2, 0]]:  xi' = A0 xi + k y + w_c,
Xi' = A0 Xi + Phi(y) (columns: -psi(y) e1 for a2, -(y - 1) e2 for a1), lam' = A0 lam + e2 v.
Then X^ = xi + Xi (a2, a1) + beta lam and eps = X - X^ obeys eps' = A0 eps - w_c:
autonomous but for the correction term w_c (29).
Step 1: z1 = y - yd, z2 = lam2 - rho^ alpha (rho = 1/beta),
alpha = yd' - xi2 - wbar.theta^ - c0 z1 - c1 g(z1), wbar = (Xi21 - psi(y), Xi22, 0)          (38)
rho^' = -gamma_rho alpha W (40); tuning tau1 = W (wbar + z2 e3) (41).
Step 2: V = V1 + z2^2/2 + |theta~|^2/(2 gamma) + beta rho~^2/(2 gamma_rho) + eps'P eps, P A0 + A0'P = -I.
The observation error enters V' as eps2 (W - rho^ z2 d alpha/dy); the correction
w_c = P^-1 e2 s / 2, s = W - rho^ z2 d alpha/dy, cancels it (49).
v = ko2 lam1 + rho^' alpha + rho^ A - c2 z2 - W theta3^ (50), A the known part of alpha',
theta^' = gamma (tau1 - rho^ (d alpha/dy) w z2) (51)-(52), giving V' = -c1 z1^4 - c2 z2^2 - |eps|^2 (53).
Discretisation: the linear filters are integrated exactly over the tick for inputs held
(y sampled, v applied: both held, as the DAC holds v); estimates by explicit Euler,
with beta^ and rho^ kept >= 1e-2 of nominal (projection: their sign is known).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from controllers._state import delegated
from controllers.electrostatic.laws import FLOOR, Gains, Limits, _Law, damping_shape

try:  # the law's tick in C (controllers/electrostatic/_law.c), bit for bit; optional
    from controllers.electrostatic._law import Core as _Core
except ImportError:  # not built (no compiler at install): the Python law
    _Core = None

PROJECTION = 1e-2  # beta^ and rho^ kept >= PROJECTION of nominal (module doc)
_NO_LIMITS = (-math.inf, math.inf)  # min(max(v, -inf), inf) is v, NaN included


class _State:
    """The Python law's state (the C core holds the same attributes)."""

    __slots__ = ("theta", "rho", "xi", "Xi", "lam", "last")


def psi(y: float) -> float:
    """Antiderivative of D: psi' = 1/y^3 + 1/(2 - y)^3, psi(1) = 0."""
    return -0.5 / (y * y) + 0.5 / ((2.0 - y) ** 2)


def _zoh(a0: np.ndarray, dt: float) -> tuple[list[list[float]], list[list[float]]]:
    """exp(A0 dt) and int_0^dt exp(A0 s) ds by their series (|A0 dt| < 1 here)."""
    ad, gd = np.eye(2), np.eye(2) * dt
    term = np.eye(2)
    for n in range(1, 30):
        term = term @ a0 * dt / n
        ad = ad + term
        gd = gd + term * dt / (n + 1)
    return ad.tolist(), gd.tolist()


class BlfOutputFeedback(_Law):
    """Adaptive observer backstepping on y = x1 alone, with the barrier V1.

    ``compiled``: the tick's arithmetic in C where the extension is built (the same bits;
    the low-pass filter and ``limits`` stay Python), else Python; :attr:`compiled` says
    which one runs.  The state attributes live in the holder ``_s`` (the C core or a
    :class:`_State`); lists read from the core are new lists: write them whole.
    """

    theta = delegated("_s", "theta", "(a2^, a1^, beta^)")
    rho = delegated("_s", "rho", "rho^, the estimate of 1/beta")
    xi = delegated("_s", "xi", "the K-filter xi; None before the first step")
    Xi = delegated("_s", "Xi", "Xi11, Xi12, Xi21, Xi22")
    lam = delegated("_s", "lam", "the input filter lambda")
    last = delegated("_s", "last", "the last step's values")

    def __init__(self, gains: Gains, nominal: Sequence[float], limits: Limits | None = None, *,
                 compiled: bool = True) -> None:
        self._compiled = bool(compiled) and _Core is not None
        self._raw = gains.lowpass <= 0.0   # _filter passes y through
        ko1, ko2 = gains.ko1, gains.ko2
        self._a0 = np.array([[-ko1, 1.0], [-ko2, 0.0]])
        p = np.linalg.solve(np.array([[-2 * ko1, -2 * ko2, 0.0], [1.0, -ko1, -ko2], [0.0, 2.0, 0.0]]),
                            np.array([-1.0, 0.0, -1.0]))  # P = [[p0, p1], [p1, p2]]
        pinv_e2 = np.linalg.solve(np.array([[p[0], p[1]], [p[1], p[2]]]), np.array([0.0, 1.0]))
        self._corr = (0.5 * float(pinv_e2[0]), 0.5 * float(pinv_e2[1]))
        self._zoh_dt: float | None = None
        super().__init__(gains, nominal, limits)

    @property
    def compiled(self) -> bool:
        """True if the C core runs the ticks."""
        return self._compiled

    def reset(self) -> None:
        if self._compiled:
            g, b = self.gains, self.barrier
            self._s = _Core((g.c0, g.c1, g.c2, g.gamma, g.gamma_rho, g.ko1, g.ko2),
                            (b.ka2, b.kb2, b.s, FLOOR),
                            (*self._corr, self.nominal[2], PROJECTION))
            if self._zoh_dt is not None:
                self._s.set_zoh(self._ad, self._gd)
        else:
            self._s = _State()
        super().reset()
        a1, a2, beta = self.nominal
        self.theta = self._initial((a2, a1, beta))   # (a2^, a1^, beta^)
        self.rho = self._initial((1.0 / beta,))[0]
        self.xi: list[float] | None = None
        self.Xi = [0.0, 0.0, 0.0, 0.0]   # Xi11, Xi12, Xi21, Xi22
        self.lam = [0.0, 0.0]

    def _discrete(self, dt: float) -> None:
        if self._zoh_dt != dt:
            self._ad, self._gd = _zoh(self._a0, dt)
            self._zoh_dt = dt
            if self._compiled:
                self._s.set_zoh(self._ad, self._gd)

    def _advance(self, x: list[float], u0: float, u1: float) -> list[float]:
        """x(k+1) = Ad x + Gd u for the input u held over the tick."""
        ad, gd = self._ad, self._gd
        return [ad[0][0] * x[0] + ad[0][1] * x[1] + gd[0][0] * u0 + gd[0][1] * u1,
                ad[1][0] * x[0] + ad[1][1] * x[1] + gd[1][0] * u0 + gd[1][1] * u1]

    def step(self, measurement: Sequence[float], reference_sample: Sequence[float], dt: float) -> float:
        """(y, ignored velocity), (yd, yd', yd'', yd''') -> v (clipped to the limits)."""
        self._discrete(dt)
        if self._compiled:
            y = measurement[0] if self._raw else self._filter(measurement[0], dt)
            lo, hi = self.limits(y) if self.limits is not None else _NO_LIMITS
            return self._s.step(y, reference_sample, dt, lo, hi)
        g = self.gains
        y = self._filter(measurement[0], dt)
        if self.xi is None:
            self.xi = [y, 0.0]  # X^(0) = (y, 0): at rest, zeta2 = x2 + a2 psi = 0 near g0
        yd, dyd, ddyd = reference_sample[0], reference_sample[1], reference_sample[2]
        th1, th2, th3 = self.theta
        rho, xi, Xi, lam = self.rho, self.xi, self.Xi, self.lam
        ko1, ko2 = g.ko1, g.ko2
        ps = psi(y)
        wb1, wb2 = Xi[2] - ps, Xi[3]          # wbar = (Xi21 - psi, Xi22, 0); w = (wbar1, wbar2, lam2)
        z1 = y - yd
        w_b, gz, dgz = self.barrier.terms(z1)
        alpha = dyd - xi[1] - wb1 * th1 - wb2 * th2 - g.c0 * z1 - g.c1 * gz
        z2 = lam[1] - rho * alpha
        dg = g.c0 + g.c1 * dgz  # d(c0 z1 + c1 g)/dz1
        da_dy = th1 * damping_shape(y) - dg
        s = w_b - rho * z2 * da_dy
        wc1, wc2 = self._corr[0] * s, self._corr[1] * s
        # tuning functions and update laws (40), (41), (51), (52)
        tau = (w_b * wb1 - rho * da_dy * wb1 * z2,
               w_b * wb2 - rho * da_dy * wb2 * z2,
               w_b * z2 - rho * da_dy * lam[1] * z2)
        dth = (g.gamma * tau[0], g.gamma * tau[1], g.gamma * tau[2])
        drho = -g.gamma_rho * alpha * w_b
        # the known part of alpha': everything but da_dy * (w.theta~ + eps2)
        dxi2 = -ko2 * xi[0] + ko2 * y + wc2
        dXi21, dXi22 = -ko2 * Xi[0], -ko2 * Xi[1] - (y - 1.0)
        known = (da_dy * (xi[1] + wb1 * th1 + wb2 * th2 + lam[1] * th3)
                 - dxi2 - th1 * dXi21 - th2 * dXi22 - wb1 * dth[0] - wb2 * dth[1]
                 + dg * dyd + ddyd)
        v = ko2 * lam[0] + drho * alpha + rho * known - g.c2 * z2 - w_b * th3
        v = self._clip(v, y)
        # advance the filters (inputs held over the tick) and the estimates
        self.xi = self._advance(xi, ko1 * y + wc1, ko2 * y + wc2)
        col1 = self._advance([Xi[0], Xi[2]], -ps, 0.0)
        col2 = self._advance([Xi[1], Xi[3]], 0.0, 1.0 - y)
        self.Xi = [col1[0], col2[0], col1[1], col2[1]]
        self.lam = self._advance(lam, 0.0, v)
        self.theta = [th1 + dt * dth[0], th2 + dt * dth[1],
                      max(th3 + dt * dth[2], PROJECTION * self.nominal[2])]
        self.rho = max(rho + dt * drho, PROJECTION / self.nominal[2])
        x2_hat = xi[1] + Xi[2] * th1 + Xi[3] * th2 + th3 * lam[1] - th1 * ps  # x2 = zeta2 - a2 psi
        self.last = {"yd": yd, "y": y, "z1": z1, "z2": z2, "v": v, "x2_hat": x2_hat,
                     "a2_hat": th1, "a1_hat": th2, "beta_hat": th3, "rho_hat": rho}
        return v


class QuadOutputFeedback(BlfOutputFeedback):
    """The output-feedback law with the barrier replaced by the quadratic z1^2/(2K)."""

    kind = "quad"
