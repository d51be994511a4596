"""Control laws of the MEMS gyroscope (Lu & Fei 2017) and the adapter the rig calls.

Model time tau = w0 t; one 1 ms tick is ``DT = 1e-3`` model units (slow motion x1000).
The board sends positions only (``PosX``, ``PosY``); velocities are estimated.

Laws (``LAWS``):
- ``rbf-bs`` (default, the paper's): backstepping on the states of the adaptive RBF
  neural observer (:mod:`controllers.gyro.observer`), a1 = a2 = 5.  Its options are
  the observer's (``ObserverGains``): ``gyro_observer.LEARNING`` gives a network
  that learns f_m (nodes over the reference's torus, sigma-modification).
- ``bs-lin``: the same backstepping and observer without its robust term and
  network (D = 0, F = 0): the paper's observer reduced to its linear gain K, for
  contrast (the disturbance then passes into the estimate).
- ``pd``: PD on the measured positions with the nominal model's feed-forward and
  a filtered derivative: no observer.

Zero-order-hold compensation [rec]: the drive is held over the tick, which acts
like a delay of h/2; at the reference frequencies (4-5 rad) and a1 = a2 = 5 that
alone would leave about 1.7 % tracking error.  So every law is evaluated at
mid-tick: the adapter samples the reference at (k + 1/2) h and the laws use their
state estimate predicted to mid-tick.
"""

from __future__ import annotations

import math
from dataclasses import fields, replace
from typing import Any, Mapping, Sequence

from controllers.gyro import observer as _observer
from controllers.gyro.observer import (NOMINAL_C, NOMINAL_K, CompiledRbfObserver, ObserverGains,
                                       RbfObserver)
from controllers.references import RefSample, Sine
from controllers.scenario import Scenario

DT = 1e-3            # model time per 1 ms tick (docs/models.md: dtau = 1e-3)
U_MAX = 3000.0       # drive range of GYR_Command ForceX/ForceY (DBC: LSB 0.1)
Refs = Sequence[RefSample]


def _clip(v: float, lim: float) -> float:
    return lim if v > lim else -lim if v < -lim else v


def _nominal_force(q: Sequence[float], v: Sequence[float]) -> tuple[float, float]:
    """K q + (D + 2 Omega) q' of the nominal model (what A's rows 2 and 4 subtract)."""
    (kxx, kxy), (_, kyy) = NOMINAL_K
    (cxx, cxy), (cyx, cyy) = NOMINAL_C
    return (kxx * q[0] + kxy * q[1] + cxx * v[0] + cxy * v[1],
            kxy * q[0] + kyy * q[1] + cyx * v[0] + cyy * v[1])


class RbfBackstepping:
    """Backstepping on the adaptive RBF neural observer's states (sections 3-4).

    The text lost (44) and (52); derived here from the Lyapunov steps it keeps.
    The observer's position rows give X1^' = X2^ + K1 y~ =: p, its estimate of q'
    (X2^ alone is biased by K1 y~ whenever y~ sits inside the boundary layer).
      e1 = X1^ - X1d,  e1' = p - X1d';  alpha = X1d' - a1 e1 (44);  e2 = p - alpha,
      so V2 = e1^2/2 has V2' = -a1 e1^2 + e1 e2 exactly.
      p' = X2^' + K1 y~', with the observer's velocity rows (48)
      X2^' = -K X1^ - (D + 2 Omega) X2^ + W^T sigma + u + v, and y~' = q' - p (unknown:
      the true velocity); alpha' = X1d'' - a1 (p - X1d').
      V3 = V2 + e2^2/2; choosing (52)
        u = K X1^ + (D + 2 Omega) X2^ - W^T sigma - v + alpha' - e1 - a2 e2
      gives V3' = -a1 e1^2 - a2 e2^2 + e2 K1 (q' - p): the paper's (53) plus a term
      bounded by the observer's velocity error (UUB, section 3).
    The drive is clipped to +-u_max inside the law, because the observer must be fed
    the drive the board really applies.

    ``compiled``: one C call per tick where the extension is built
    (:class:`CompiledRbfObserver`, the same bits, the torus too); else Python.
    :attr:`compiled` says which one runs.
    """

    default_gains = ObserverGains()

    def __init__(self, *, a1: float = 5.0, a2: float = 5.0, u_max: float = U_MAX,
                 compiled: bool = True, **gains: float) -> None:
        names = {f.name for f in fields(ObserverGains)}
        for key in gains:
            if key not in names:
                raise ValueError(f"unknown gyro law option {key!r}; known: "
                                 f"{sorted(names | {'a1', 'a2', 'u_max', 'compiled'})}")
        self.a1, self.a2, self.u_max = a1, a2, u_max  # fixed once the observer is made
        self.gains = replace(self.default_gains, **gains)
        self._compiled = bool(compiled) and _observer._Core is not None
        self._observers: dict[float, RbfObserver] = {}
        self.obs = self._observer(DT)
        self.reset()

    def _observer(self, dt: float) -> RbfObserver:
        if dt not in self._observers:
            self._observers[dt] = (CompiledRbfObserver(self.gains, dt, (self.a1, self.a2, self.u_max))
                                   if self._compiled else RbfObserver(self.gains, dt))
        return self._observers[dt]

    @property
    def compiled(self) -> bool:
        """True if the C core runs the ticks."""
        return self._compiled

    def reset(self) -> None:
        for o in self._observers.values():
            o.reset()
        self.u = (0.0, 0.0)

    def coast(self) -> None:
        """One tick without a measurement: the board held the last drive."""
        self.obs.coast(self.u)

    def step(self, measurement: Sequence[float], reference_sample: Refs, dt: float) -> tuple[float, float]:
        """Drive (ux, uy) for positions ``measurement`` and mid-tick references (x, y)."""
        obs = self._observer(dt)
        if obs is not self.obs:       # a new tick length: carry the estimate over
            obs.xhat, self.obs = list(self.obs.xhat), obs
        if self._compiled:
            self.u = obs.core.step(measurement[0], measurement[1], reference_sample, self.u)
            return self.u
        obs.correct((measurement[0], measurement[1]))
        xm = obs.half_step(self.u)    # mid-tick estimate (the previous drive is close enough)
        a1, a2, k1 = self.a1, self.a2, self.gains.k1
        fk = _nominal_force(xm[:2], xm[2:])
        u = []
        for i, (r, r1, r2, _) in enumerate(reference_sample):
            e1 = xm[i] - r
            alpha = r1 - a1 * e1
            p = xm[2 + i] + k1 * obs.innov[i]
            e2 = p - alpha
            dalpha = r2 - a1 * (p - r1)
            ui = fk[i] - obs.fhat[i] - obs.robust[i] + dalpha - e1 - a2 * e2
            u.append(_clip(ui, self.u_max))
        self.u = (u[0], u[1])
        obs.predict(self.u)
        return self.u

    def monitor(self) -> dict[str, float]:
        if self._compiled:
            return self.obs.core.monitor()
        o = self.obs
        return {"xhat": o.xhat[0], "yhat": o.xhat[1], "vxhat": o.xhat[2], "vyhat": o.xhat[3],
                "innov_x": o.innov[0], "innov_y": o.innov[1],
                "robust_x": o.robust[0], "robust_y": o.robust[1],
                "fhat_x": o.fhat[0], "fhat_y": o.fhat[1], "w_norm": o.w_norm}


class LinearObserverBackstepping(RbfBackstepping):
    """``bs-lin``: the same law on the observer with D = 0 and F = 0 (linear gain K only)."""

    default_gains = ObserverGains(robust=0.0, f=0.0)


class PositionPD:
    """``pd``: nominal feed-forward + PD on measured positions, derivative filtered.

    u = K r + (D + 2 Omega) r' + r'' + kp (r - y) + kd (r' - y_dot), with y_dot from
    y through s wf / (s + wf), discretised exactly (pole e^{-wf h}).
    """

    def __init__(self, *, kp: float = 500.0, kd: float = 30.0, wf: float = 200.0,
                 u_max: float = U_MAX) -> None:
        self.kp, self.kd, self.wf, self.u_max = kp, kd, wf, u_max
        self.reset()

    def reset(self) -> None:
        self._z: list[float] | None = None   # filter state: low-passed position
        self.vel = [0.0, 0.0]

    def coast(self) -> None:
        """Nothing to propagate: the filter waits for the next measurement."""

    def step(self, measurement: Sequence[float], reference_sample: Refs, dt: float) -> tuple[float, float]:
        if self._z is None:
            self._z = [measurement[0], measurement[1]]
        lag = math.exp(-self.wf * dt)
        for i in range(2):   # z' = wf (y - z), y_dot = wf (y - z)
            self._z[i] = lag * self._z[i] + (1.0 - lag) * measurement[i]
            self.vel[i] = self.wf * (measurement[i] - self._z[i])
        rq = [s[0] for s in reference_sample]
        rv = [s[1] for s in reference_sample]
        ff = _nominal_force(rq, rv)
        return tuple(_clip(ff[i] + s[2] + self.kp * (s[0] - measurement[i])
                           + self.kd * (s[1] - self.vel[i]), self.u_max)
                     for i, s in enumerate(reference_sample))  # type: ignore[return-value]

    def monitor(self) -> dict[str, float]:
        return {"vxhat": self.vel[0], "vyhat": self.vel[1]}


LAWS: dict[str, type] = {"rbf-bs": RbfBackstepping, "bs-lin": LinearObserverBackstepping,
                         "pd": PositionPD}
DEFAULT_LAW = "rbf-bs"

_REF = (Sine(0.0, 1.0, 4.17), Sine(0.0, 1.2, 5.11))   # [lit] xd, yd
_DUR = 30.0   # model units (30 s of wall time at 1 kHz); the paper shows about 50
SCENARIOS = {
    "sine": Scenario("sine", _REF, _DUR, "xd = sin(4.17 t), yd = 1.2 sin(5.11 t), "
                     "d = 10 sin(t) per axis, K and D +-10 % off nominal",
                     device_options={"disturbance": "sine", "spread": 0.1}, skip=_DUR / 2),
    "random": Scenario("random", _REF, _DUR, "the same references, d = 10 x uniform random "
                       "(zero mean, unit variance) per axis and tick, K and D +-10 %",
                       device_options={"disturbance": "random", "spread": 0.1}, skip=_DUR / 2),
    "nominal": Scenario("nominal", _REF, _DUR, "the same references, no disturbance, "
                        "nominal parameters", device_options={"disturbance": "none"},
                        skip=_DUR / 2),
}
DEFAULT_SCENARIO = "sine"


class Controller:
    """A gyroscope law behind the frame protocol's signals (docs/ARCHITECTURE.md).

    ``step`` takes ``PosX``/``PosY`` at tick k and returns ``ForceX``/``ForceY``,
    within +-U_MAX (the laws clip, since the observer must know the applied drive).
    A jump in k (lost sensor frames) coasts the law through the missing ticks.
    """

    dt = DT

    def __init__(self, law: str = DEFAULT_LAW, scenario: str = DEFAULT_SCENARIO,
                 **explicit_options: Any) -> None:
        if law not in LAWS:
            raise ValueError(f"unknown gyro law {law!r}; known: {sorted(LAWS)}")
        if scenario not in SCENARIOS:
            raise ValueError(f"unknown gyro scenario {scenario!r}; known: {sorted(SCENARIOS)}")
        self.law_name, self.scenario = law, SCENARIOS[scenario]
        options = {**self.scenario.law_options, **explicit_options}
        try:
            self.law = LAWS[law](**options)
        except TypeError as exc:
            raise ValueError(f"bad option for gyro law {law!r}: {exc}") from exc
        self.reset()

    def reset(self) -> None:
        self.law.reset()
        self._k: int | None = None
        self._last: tuple[float, float, float, float, float] | None = None  # t, y, u of the last step

    def step(self, sensors: Mapping[str, float], k: int) -> dict[str, float]:
        """Sensor signals at tick k -> command signals (model time k * dt)."""
        if self._k is not None:
            for _ in range(k - self._k - 1):
                self.law.coast()
        self._k = k
        dt = self.dt
        t = k * dt
        yx, yy = sensors["PosX"], sensors["PosY"]
        rx, ry = self.scenario.reference   # type: ignore[misc]
        tm = t + 0.5 * dt
        ux, uy = self.law.step((yx, yy), (rx(tm), ry(tm)), dt)
        self._last = (t, yx, yy, ux, uy)
        return {"ForceX": ux, "ForceY": uy}

    def monitor(self) -> dict[str, float]:
        """References, tracking errors (measured - reference) and estimates of the last step."""
        if self._last is None:
            return {}
        t, yx, yy, ux, uy = self._last   # the law's state is still that step's
        rx, ry = self.scenario.reference   # type: ignore[misc]
        nx, ny = rx(t)[0], ry(t)[0]
        return {"ref_x": nx, "ref_y": ny, "err_x": yx - nx, "err_y": yy - ny, "u_x": ux, "u_y": uy,
                **self.law.monitor()}
