"""Control laws of the servo valve board (Wang et al., ISA Trans. 2022, section 3).

State of the law's model (9): x1 = xp (m), x2 = vp (m/s), x3 = PL = (A1 P1 - A2 P2) / m
(m/s^2).  Measurement (what the board sends): ``(Position, P1, P2)`` in m, Pa, Pa.
Reference sample: ``(r, r', r'', r''')`` (m, m/s, ...); the backstepping laws use ``r``
only and derive r' themselves, as on the paper's rig.  Output: spool command u in the
paper's normalised units, -1..1 (+-100 % spool, +-10 V); not saturated here (the
adapter saturates).  Time in physical seconds; ``dt`` is passed to every step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

from controllers._state import delegated

try:  # the backstepping laws' tick in C (controllers/hydraulic/_law.c), bit for bit; optional
    from controllers.hydraulic._law import Core as _Core, Diff as _Diff
except ImportError:  # not built (no compiler at install): the Python laws
    _Core = _Diff = None

Measurement = Sequence[float]
RefSample = Sequence[float]


@dataclass(frozen=True)
class PlantModel:
    """The nominal plant the laws know (the paper's numbers; docs/models.md section 1).

    The same values as ``firmware_sim.hydraulic.params.NOMINAL`` (a test checks it);
    repeated here because a law must not import the emulator, and because a real
    controller only knows the data sheet, not the plant.
    """

    m: float = 1.039
    A1: float = 2.01e-4
    A2: float = 1.23e-4
    b: float = 30.0
    Vh: float = 2e-5
    beta: float = 1.5e8
    Ps: float = 3e6
    Pr: float = 1e5
    Ci: float = 5e-15 / 60000.0
    L: float = 0.1
    kq: float = 5.0 / 60000.0 / math.sqrt(35e5)
    dp_reg: float = 1e4


class TrackingDifferentiator:
    """Linear TD (26): v1' = v2, v2' = -wt^2 (v1 - r) - 2 wt v2; v2 substitutes r'.

    Discretised exactly for an input held over the step (zero-order hold), so it is
    stable and accurate for any wt * dt (at the rig's wt = 80, wt * dt = 0.08).
    """

    def __init__(self, wt: float) -> None:
        if wt <= 0.0:
            raise ValueError(f"tracking differentiator needs wt > 0, got {wt!r}")
        self.wt = wt
        self._dt = -1.0
        self.reset()

    def reset(self) -> None:
        self.v1: float | None = None
        self.v2 = 0.0

    def _coefficients(self, dt: float) -> None:
        w, e = self.wt, math.exp(-self.wt * dt)
        self._c = (e * (1.0 + w * dt), e * dt, -e * w * w * dt, e * (1.0 - w * dt))
        self._dt = dt

    def update(self, r: float, dt: float) -> float:
        """Feed the input ``r`` held over ``dt``; return the derivative substitute v2."""
        if self.v1 is None:  # start on the input, at rest: no start-up kick
            self.v1 = r
            return 0.0
        if dt != self._dt:
            self._coefficients(dt)
        c11, c12, c21, c22 = self._c
        d = self.v1 - r
        self.v1, self.v2 = r + c11 * d + c12 * self.v2, c21 * d + c22 * self.v2
        return self.v2


class BackwardDifference:
    """The BC baseline's derivative: (x_k - x_{k-1}) / dt (the paper's introduction)."""

    def __init__(self, wt: float = 0.0) -> None:  # wt: same signature as the TD; unused
        self.reset()

    def reset(self) -> None:
        self.v1: float | None = None
        self.v2 = 0.0

    def update(self, r: float, dt: float) -> float:
        self.v2 = 0.0 if self.v1 is None else (r - self.v1) / dt
        self.v1 = r
        return self.v2


class _State:
    """The Python law's own state (the C core holds the same attribute)."""

    __slots__ = ("last",)


class Backstepping:
    """TD-based backstepping (BC-TD), eqs. (13)-(26) with the bounded beta_b of Remark 3.

    Defaults are the gains tuned for the emulated rig (beta = 1.5e8, 1 ms, noise-free
    LVDT; see the tuning note in ``controllers/hydraulic.py``).  The paper's own gains are
    ``PAPER_RIG_GAINS`` (1 kHz rig) and ``PAPER_SIM_GAINS`` (Table 1, continuous time).

    ``compiled``: each tick in C where the extension is built (the same bits), else Python;
    :attr:`compiled` says which one runs.  Compiled, the four differentiators are the C
    core's (same attributes, ``update`` and ``reset``), shared with it: replace none of them.
    """

    differentiator = TrackingDifferentiator
    last = delegated("_s", "last", "the last step's values (from the C core: a new dict per read)")

    def __init__(self, k1: float = 400.0, k2: float = 200.0, k3: float = 300.0, wt: float = 100.0,
                 w_vel: float = 500.0, bm_spread: float = 5.0, delta_b: float = 1.0,
                 k2r_max: float = 100.0, model: PlantModel | None = None, *,
                 compiled: bool = True) -> None:
        self.k1, self.k2, self.k3 = k1, k2, k3
        self.bm_spread, self.delta_b, self.k2r_max = bm_spread, delta_b, k2r_max
        self.model = model or PlantModel()
        mo = self.model
        self.bm_hat = mo.b / mo.m
        self._a1m, self._a2m = mo.A1 / mo.m, mo.A2 / mo.m
        # the model's numbers as one tuple, and its two factors, computed as step writes them:
        # -beta / m * (...) and kq * beta / m * (...) evaluate the factor first
        self._mo = (mo.Vh, mo.A1, mo.A2, mo.L, mo.Ci, mo.Ps, mo.Pr, mo.dp_reg,
                    -mo.beta / mo.m, mo.kq * mo.beta / mo.m)
        diff = self.differentiator
        # TD1..TD3 of Fig. 2 (r, alpha, beta) share wt (Remark 4); the velocity comes from
        # a TD on the measured position (the rig measures no velocity) with its own w_vel.
        rates = (w_vel, wt, wt, wt)
        tds = [diff(w) for w in rates]  # (checks the rates)
        self._compiled = bool(compiled) and _Core is not None and diff in _C_KINDS
        if self._compiled:  # the C differentiators: the same attributes and methods
            tds = [_Diff(diff is TrackingDifferentiator, w) for w in rates]
        self._td_vel, self._td_r, self._td_a, self._td_b = tds
        self.reset()

    @property
    def compiled(self) -> bool:
        """True if the C core runs the ticks (``compiled=False``: the Python reference)."""
        return self._compiled

    def reset(self) -> None:
        """Differentiators at rest, no ``last``; the C core takes the gains as they are now."""
        tds = (self._td_vel, self._td_r, self._td_a, self._td_b)
        for td in tds:
            td.reset()
        self._s = (_Core((self.k1, self.k2, self.k3, self.bm_spread, self.delta_b, self.k2r_max,
                          self.bm_hat, self._a1m, self._a2m), self._mo, tds)
                   if self._compiled else _State())
        self.last: dict[str, float] = {}

    def step(self, measurement: Measurement, reference_sample: RefSample, dt: float) -> float:
        """One control period: measured (xp, P1, P2) and r -> spool command u (unsaturated)."""
        if self._compiled:
            return self._s.step(measurement, reference_sample, dt)
        y, P1, P2 = measurement[0], measurement[1], measurement[2]
        r = reference_sample[0]
        x2 = self._td_vel.update(y, dt)
        x3 = self._a1m * P1 - self._a2m * P2
        # Step 1, (16): alpha = v2^r - k1 e1.
        e1 = y - r
        alpha = self._td_r.update(r, dt) - self.k1 * e1
        # Step 2, (21): beta = -e1 - k2 e2 + bm^ x2 + v2^alpha - beta_b.  Remark 3:
        # beta_b = k2r e2 with k2r >= bm~max^2 x2^2 / (4 delta_b) makes -e2 (beta_b - bm~ x2)
        # <= delta_b; k2r is bounded by k2r_max so that k2 + k2r stays sound at the tick.
        e2 = x2 - alpha
        k2r = min(self.bm_spread ** 2 * x2 * x2 / (4.0 * self.delta_b), self.k2r_max)
        beta = -e1 - self.k2 * e2 + self.bm_hat * x2 + self._td_a.update(alpha, dt) - k2r * e2
        # Step 3, (24): u = (-e2 - k3 e3 + v2^beta - (A1m f3 - A2m f4)) / (A1m g3 - A2m g4).
        e3 = x3 - beta
        Vh, A1, A2, L, Ci, Ps, Pr, dp_reg, nbm, kbm = self._mo
        V1 = Vh + A1 * y
        V2 = Vh + A2 * (L - y)
        leak = Ci * (P1 - P2)
        # A1m f3 - A2m f4 from (7); the text's f4 has "A1 x2", a typo for A2 x2 (rod side).
        f = nbm * (A1 * (A1 * x2 + leak) / V1 + A2 * (A2 * x2 + leak) / V2)
        num = -e2 - self.k3 * e3 + self._td_b.update(beta, dt) - f
        # g3, g4 depend on the sign of u through R1, R2; the denominator is positive for
        # either sign, so sign(u) = sign(num) and R1, R2 follow from it.
        if num >= 0.0:
            d1, d2 = Ps - P1, P2 - Pr
        else:
            d1, d2 = P1 - Pr, Ps - P2
        R1 = _orifice(d1, dp_reg)
        R2 = _orifice(d2, dp_reg)
        den = kbm * (A1 * R1 / V1 + A2 * R2 / V2)
        u = num / max(den, 1e-12)
        self.last = {"e1": e1, "v_hat": x2, "PL": x3, "alpha": alpha, "beta": beta,
                     "e2": e2, "e3": e3, "u_raw": u}
        return u


class NumericalBackstepping(Backstepping):
    """BC: the same law, each derivative by backward difference (the paper's Fig. 4 baseline)."""

    differentiator = BackwardDifference


_C_KINDS = (TrackingDifferentiator, BackwardDifference)  # the differentiators the C core has


class PI:
    """PI position law: u = Kp e + Ki int e dt, e = r - xp in metres, u in -1..1 [paper gains].

    The paper gives Kp = 90, Ki = 10 for the elbow without units; read with the error
    in metres and u normalised (docs/models.md), they give errors of Table 4's order.  The
    integrator stops while u is saturated (conditional integration: no wind-up).
    """

    def __init__(self, kp: float = 90.0, ki: float = 10.0, u_max: float = 1.0) -> None:
        self.kp, self.ki, self.u_max = kp, ki, u_max
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0
        self.last: dict[str, float] = {}

    def step(self, measurement: Measurement, reference_sample: RefSample, dt: float) -> float:
        e = reference_sample[0] - measurement[0]
        u = self.kp * e + self.ki * (self.integral + e * dt)
        if abs(u) < self.u_max:
            self.integral += e * dt
        self.last = {"e1": -e, "integral": self.integral, "u_raw": u}
        return u


def _orifice(dp: float, dp_reg: float) -> float:
    """The orifice's sqrt(dp), regularised as the plant's (odd, smooth at zero)."""
    return dp / math.sqrt(math.sqrt(dp * dp + dp_reg * dp_reg))


PAPER_RIG_GAINS = {"k1": 60.0, "k2": 40.0, "k3": 120.0, "wt": 80.0}
"""BC-TD gains of the paper's 1 kHz rig (section 5)."""
PAPER_SIM_GAINS = {"k1": 150.0, "k2": 80.0, "k3": 1200.0, "wt": 100.0}
"""BC-TD / BC gains of the paper's simulation (Table 1): k3 * 1 ms = 1.2, too high for the tick."""
