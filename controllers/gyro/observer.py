"""The gyroscope's adaptive RBF neural observer (Lu & Fei 2017, section 3), sampled at the tick.

Continuous observer, eq. (7), in the paper's normalised units (tau = w0 t):

    X^' = A X^ + B (W^T sigma(X^) + u + v) + K y~,      y~ = y - C^T X^
    v   = D sat(y~ / phi)                               robust term, Remark 3 (31)
    W^' = F sigma_bar y~^T,  sigma_bar = sigma / (s+3)  adaptation, eq. (29)

Choices where the text lost the equations (documented, not the paper's digits):
- K is 4x2; the paper gives it as diag(900, 900).  We read it as the injection
  into the position rows (K1 = 900 I, velocity rows 0): then H(s) = C^T(sI-A+KC^T)^-1 B
  has relative degree 2 and H(s) L(s), L(s) = s + 3, has relative degree 1 and is
  SPR per axis (3 (w^2 - W^2) + 900 W^2 > 0 for all W), as Lemma 1 needs.
- The robust term of (31) is D y~/|y~| (a sign).  At a 1 ms zero-order hold a
  sign of gain 900 chatters, so it gets a boundary layer of width ``phi``; inside
  it v is a linear velocity-row gain g = D/phi on y~.  v then estimates the lumped
  uncertainty delta = f_m + d with bandwidth about g/K1, and what it misses
  (about K1 delta'/g) is what the loop tracks with: phi = 2e-3 (g = 4.5e5, bandwidth
  500) gives 0.3-0.5 % RMS tracking error with d and a 10 % f_m; phi = 1e-2 gave
  1.5-2.5 %.  Smaller phi buys accuracy with drive jitter (g x 1 LSB = 45 per LSB
  of pick-off) and is unstable at 1 ms below phi = 5e-4.
- The Gaussians are exp(-|X^ - c|^2 / (2 b^2)) (the Fei group's convention).
- The paper gives every node the same centre (c = 0.1 * ones) and W^(0) = 0, so
  all nodes have the same output, filter state and weight row at every step:
  the observer keeps one of each and multiplies by the node count (W^T sigma =
  n w sigma), the same numbers as n copies at a fraction of the 1 ms budget.
  With these settings the Gaussian is about 1e-5 once the state moves (|X^ - c|
  reaches 6, b = 0.3), the weights stay about 1e-10 and the robust term carries
  the whole uncertainty.

A network that learns (``grid`` > 0, :data:`LEARNING`, an option; the defaults stay
the paper's): grid^2 nodes on the reference's torus, centre (i, j) at
(Ax sin a_i, Ay sin b_j, Vx cos a_i, Vy cos b_j) with a_i, b_j = 2 pi i / grid and
(Ax, Ay, Vx, Vy) = ``region`` (the references' amplitudes of x, y, x', y'), so every
state the tracking loop visits has nodes near it.  Distances are taken per state in
units of ``region``, so one width b serves positions and velocities.  The adaptation
gets sigma-modification, W^' = F (sigma_bar y~^T - kappa W^): without it a large F
lets W^ drift on what the network cannot represent (d(t), quantisation) and
diverge (F = 1e7 does); with it W^ stays bounded by |sigma_bar| |y~| / kappa, and the
leak rate F kappa grows with F (kappa = 5e-8: 0.05 per tau at F = 1e6, 0.5 at 1e7).
A box projection of the weights alone (|W^_ij| <= 100) did not stop F = 1e7 from
drifting to a useless estimate; sigma-modification did.

Discretisation (a predictor over the tick h): u, v, W^T sigma and y~ are held, so
the exact zero-order-hold solution is X^+ = Phi X^ + G (u + W^T sigma + v) + GK y~,
Phi = e^{A h}.  The plant's drive really is held, so the model part is exact; a
forward-Euler step of the gain 900 (K1 h = 0.9) would not be.  In the linear zone
the error matrix Phi - (GK + G D/phi) C^T has spectral radius 0.57 at h = 1e-3;
:class:`RbfObserver` refuses gains whose sampled error dynamics are unstable.
sigma_bar is filtered exactly (e^{-3h}); W uses forward Euler (F h = 1e-5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controllers._state import delegated

try:  # one law tick in C (controllers/gyro/_law.c), bit for bit; optional
    from controllers.gyro._law import Core as _Core
except ImportError:  # not built (no compiler at install): the Python observer
    _Core = None

# The controller's copy of the nominal model (firmware_sim.gyro.params [lit]); the
# plant's true parameters may differ (f_m).  tests/test_law_gyro.py checks they agree.
NOMINAL_K = ((355.3, 70.99), (70.99, 532.9))
NOMINAL_C = ((0.01, 0.002 - 2 * 0.1), (0.002 + 2 * 0.1, 0.01))  # D + 2 Omega, Oz = 0.1


def expm(m: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (small matrices)."""
    norm = float(np.abs(m).sum(axis=1).max())
    s = max(0, int(math.ceil(math.log2(norm / 0.25)))) if norm > 0.25 else 0
    a = m / 2.0 ** s
    term, out = np.eye(len(m)), np.eye(len(m))
    for i in range(1, 20):
        term = term @ a / i
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def model_matrix() -> np.ndarray:
    """The paper's A for X = [x, x', y, y'] reordered to X = [x, y, x', y']."""
    a = np.zeros((4, 4))
    a[0, 2] = a[1, 3] = 1.0
    a[2:, :2] = -np.array(NOMINAL_K)
    a[2:, 2:] = -np.array(NOMINAL_C)
    return a


def zoh(a: np.ndarray, b: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation: (e^{A h}, integral_0^h e^{A s} ds B)."""
    n, m = b.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = a * h, b * h
    e = expm(aug)
    return e[:n, :n], e[:n, n:]


@dataclass(frozen=True)
class ObserverGains:
    """The paper's observer numbers (section 5) and the boundary layer of the robust term."""

    k1: float = 900.0       # [paper] observer gain K = diag(900, 900), position rows
    robust: float = 900.0   # [paper] robust gain D = diag(900, 900)
    phi: float = 2e-3       # [rec] boundary layer of D sat(y~/phi): D/phi = 4.5e5
    f: float = 0.01         # [paper] adaptation gain F = 0.01 I
    nodes: int = 40         # [paper] hidden nodes
    centre: float = 0.1     # [paper] c = 0.1 * ones
    width: float = 0.3      # [paper] b = 0.3 * ones
    filter_pole: float = 3.0  # [paper] L^-1(s) = 1 / (s + 3)
    grid: int = 0           # [rec] 0: every node at ``centre`` (the paper); n: n x n nodes on the torus
    region: tuple[float, float, float, float] = (1.0, 1.2, 4.17, 6.132)  # [lit] amplitudes of xd, yd, xd', yd'
    kappa: float = 0.0      # [rec] sigma-modification, W^' = F (sigma_bar y~^T - kappa W^); 0: the paper's


LEARNING = {"grid": 14, "width": 0.4, "f": 1e6, "kappa": 5e-8}
"""[rec] Observer options for a network that learns f_m (module doc): 196 nodes."""


class RbfObserver:
    """Sampled adaptive RBF neural state observer for X = [x, y, x', y'] (see module doc)."""

    def __init__(self, gains: ObserverGains, h: float) -> None:
        self.gains, self.h = gains, h
        a = model_matrix()
        bk = np.zeros((4, 4))
        bk[2, 0] = bk[3, 1] = 1.0          # B: force into the velocity rows
        bk[0, 2] = bk[1, 3] = gains.k1     # K: innovation into the position rows
        self._phi, g = zoh(a, bk, h)
        self._phi_half, g_half = zoh(a, bk, 0.5 * h)
        c = np.zeros((2, 4))
        c[0, 0] = c[1, 1] = 1.0
        lin = g[:, :2] * (gains.robust / gains.phi if gains.phi > 0 else 0.0) + g[:, 2:]
        self.spectral_radius = float(max(abs(np.linalg.eigvals(self._phi - lin @ c))))
        if self.spectral_radius >= 1.0:
            raise ValueError(f"gyro observer gains k1={gains.k1}, robust={gains.robust}, "
                             f"phi={gains.phi} are unstable at h={h}: "
                             f"spectral radius {self.spectral_radius:.3f}")
        self._rows = [tuple(float(v) for v in np.concatenate([self._phi[i], g[i]]))
                      for i in range(4)]
        self._rows_half = [tuple(float(v) for v in np.concatenate([self._phi_half[i], g_half[i]]))
                           for i in range(4)]
        self._centre = gains.centre  # every node's centre (see the module doc)
        self._inv2b2 = 1.0 / (2.0 * gains.width ** 2)
        self._grid = _torus(gains.grid, gains.region) if gains.grid else None
        # the torus as float rows: the per-tick loops below are plain float arithmetic in a
        # fixed order, which the C core repeats bit for bit (numpy's exp and sums would not be)
        self._centres = [tuple(map(float, row)) for row in self._grid] if gains.grid else []
        self._inv_region = tuple(1.0 / float(v) for v in gains.region)
        self._lag = math.exp(-gains.filter_pole * h)
        self._lag_in = (1.0 - self._lag) / gains.filter_pole
        self.reset()

    def reset(self) -> None:
        """X^ = 0 (the paper's X0), W^ = 0, filter state 0."""
        self.xhat = [0.0, 0.0, 0.0, 0.0]
        self._w = (0.0, 0.0)  # the weight row every node shares
        if self._grid is not None:
            n = len(self._grid)
            self._wg = [(0.0, 0.0)] * n       # W^, a row (x, y) per node
            self._sigma_g, self._sbar_g = [0.0] * n, [0.0] * n
        self._sigma = 0.0
        self._sbar = 0.0
        self.innov = (0.0, 0.0)
        self.robust = (0.0, 0.0)
        self.fhat = (0.0, 0.0)

    @property
    def weights(self) -> np.ndarray:
        """W^, nodes x 2 (with the paper's shared centre its rows are all the same)."""
        if self._grid is not None:
            return np.array(self._wg, float)
        return np.tile(self._w, (self.gains.nodes, 1))

    @property
    def w_norm(self) -> float:
        """Frobenius norm of W^."""
        if self._grid is not None:
            acc = 0.0
            for wx, wy in self._wg:
                acc = acc + wx * wx + wy * wy
            return math.sqrt(acc)
        return math.sqrt(self.gains.nodes) * math.hypot(*self._w)

    def correct(self, y: tuple[float, float]) -> None:
        """Take the measured positions: innovation, robust term, network output."""
        g = self.gains
        x = self.xhat
        ex, ey = y[0] - x[0], y[1] - x[1]
        self.innov = (ex, ey)
        if g.phi > 0:
            self.robust = (g.robust * max(-1.0, min(1.0, ex / g.phi)),
                           g.robust * max(-1.0, min(1.0, ey / g.phi)))
        else:
            self.robust = (math.copysign(g.robust, ex) if ex else 0.0,
                           math.copysign(g.robust, ey) if ey else 0.0)
        if self._grid is not None:
            self._correct_grid(x)
            return
        c = self._centre
        dist2 = (x[0] - c) ** 2 + (x[1] - c) ** 2 + (x[2] - c) ** 2 + (x[3] - c) ** 2
        self._sigma = math.exp(-dist2 * self._inv2b2)
        scale = g.nodes * self._sigma
        self.fhat = (scale * self._w[0], scale * self._w[1])

    def _correct_grid(self, x: list[float]) -> None:
        """sigma_i = exp(-|(X^ - c_i) / region|^2 / (2 b^2)) per node, W^T sigma summed in node order."""
        x0, x1, x2, x3 = x
        r0, r1, r2, r3 = self._inv_region
        k = self._inv2b2
        fx = fy = 0.0
        sigma = []
        for (c0, c1, c2, c3), (wx, wy) in zip(self._centres, self._wg):
            d0, d1, d2, d3 = (x0 - c0) * r0, (x1 - c1) * r1, (x2 - c2) * r2, (x3 - c3) * r3
            s = math.exp(-(d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3) * k)
            sigma.append(s)
            fx = fx + s * wx
            fy = fy + s * wy
        self._sigma_g = sigma
        self.fhat = (fx, fy)

    def _propagate(self, rows: list, u: tuple[float, float], innov: tuple[float, float]) -> list[float]:
        ix, iy = u[0] + self.fhat[0] + self.robust[0], u[1] + self.fhat[1] + self.robust[1]
        x = self.xhat
        return [r[0] * x[0] + r[1] * x[1] + r[2] * x[2] + r[3] * x[3]
                + r[4] * ix + r[5] * iy + r[6] * innov[0] + r[7] * innov[1] for r in rows]

    def half_step(self, u: tuple[float, float]) -> list[float]:
        """The estimate at mid-tick under drive ``u`` (for zero-order-hold compensation)."""
        return self._propagate(self._rows_half, u, self.innov)

    def predict(self, u: tuple[float, float]) -> None:
        """Advance X^ over the tick with the held drive; adapt W^ (eq. (29))."""
        self.xhat = self._propagate(self._rows, u, self.innov)
        if self._grid is not None:
            hf, kappa = self.h * self.gains.f, self.gains.kappa
            ex, ey = self.innov
            self._wg = [(wx + hf * (sb * ex - kappa * wx), wy + hf * (sb * ey - kappa * wy))
                        for (wx, wy), sb in zip(self._wg, self._sbar_g)]
            lag, lag_in = self._lag, self._lag_in
            self._sbar_g = [lag * sb + lag_in * s for sb, s in zip(self._sbar_g, self._sigma_g)]
            return
        if self.gains.kappa:
            keep = 1.0 - self.h * self.gains.f * self.gains.kappa
            self._w = (self._w[0] * keep, self._w[1] * keep)
        if self.gains.f:
            step = self.h * self.gains.f * self._sbar
            self._w = (self._w[0] + step * self.innov[0], self._w[1] + step * self.innov[1])
        self._sbar = self._lag * self._sbar + self._lag_in * self._sigma

    def coast(self, u: tuple[float, float]) -> None:
        """Advance X^ over a tick with no measurement (a lost sensor frame)."""
        self.xhat = self._propagate(self._rows, u, (0.0, 0.0))


class CompiledRbfObserver(RbfObserver):
    """:class:`RbfObserver` whose state lives in the C core (the paper's path and the torus).

    ``core.step`` is one tick of the backstepping law on it (``RbfBackstepping.step``),
    ``core.coast`` a tick without a measurement, with the Python code's bits; the state
    attributes read and write the core (``xhat`` reads as a new list: write it whole).
    ``law`` is the law's (a1, a2, u_max).
    """

    xhat = delegated("core", "xhat", "X^ = [x, y, x', y']")
    innov = delegated("core", "innov", "y~ of the last correct")
    robust = delegated("core", "robust", "v of the last correct")
    fhat = delegated("core", "fhat", "W^T sigma of the last correct")
    _w = delegated("core", "w", "the weight row every node shares")
    _sigma = delegated("core", "sigma", "the Gaussian of the last correct")
    _sbar = delegated("core", "sbar", "sigma through L^-1(s)")
    _wg = delegated("core", "wg", "the torus: W^, a row (x, y) per node")
    _sigma_g = delegated("core", "sigma_g", "the torus: each node's Gaussian")
    _sbar_g = delegated("core", "sbar_g", "the torus: each node's filtered Gaussian")

    def __init__(self, gains: ObserverGains, h: float, law: tuple[float, float, float]) -> None:
        if _Core is None:
            raise RuntimeError("the gyro law's C core (controllers/gyro/_law.c) is not built")
        self._law = law
        super().__init__(gains, h)

    def reset(self) -> None:
        """A new core, then the reference's initial state written through the attributes."""
        g = self.gains
        self.core = _Core(self._rows, self._rows_half,
                          (g.k1, g.robust, g.phi, self._centre, self._inv2b2, g.f, g.kappa, self.h,
                           self._lag, self._lag_in, g.nodes, math.sqrt(g.nodes)),
                          self._law, (*NOMINAL_K[0], NOMINAL_K[1][1], *NOMINAL_C[0], *NOMINAL_C[1]),
                          (self._centres, self._inv_region) if self._centres else None)
        super().reset()

    def coast(self, u: tuple[float, float]) -> None:
        self.core.coast(u)


def _torus(n: int, region: tuple[float, float, float, float]) -> np.ndarray:
    """n^2 centres on the references' torus (module doc), rows [x, y, x', y']."""
    a = 2.0 * math.pi * np.arange(n) / n
    ai, bj = (m.ravel() for m in np.meshgrid(a, a, indexing="ij"))
    ax, ay, vx, vy = region
    return np.column_stack([ax * np.sin(ai), ay * np.sin(bj), vx * np.cos(ai), vy * np.cos(bj)])
