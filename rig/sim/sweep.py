"""``rig sweep``: a measured closed-loop frequency response, and the linearised model to check it.

:func:`frequency_response` runs a stepped sine through the real frames in lockstep: for
each frequency one run whose reference is ``offset + amplitude sin(2 pi f t)``, the
device firmware and the controller node exchanging the encoded frames; the response is
the least-squares fundamental of the *sensed* position (as the controller receives it)
over whole periods after a settling time, divided by the reference's.

:func:`linearised_response` is the same loop on paper: the plant linearised at rest at
``offset`` (a numerical Jacobian of the emulator's own rates; the flow gain is the mean of
its two spool directions, what a central difference at xv = 0 gives), discretised with a
zero-order hold over the 1 ms tick, closed by the discrete PI exactly as the law computes
it (u_k = kp e_k + ki (I_{k-1} + e_k dt)).  Coulomb friction has no linearisation: compare on
the frictionless plant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np

from controllers.references import Sine
from rig import registry
from rig.sim.lockstep import run_lockstep

DT = 1e-3


@dataclass(frozen=True)
class Response:
    freq: np.ndarray        # Hz
    magnitude_db: np.ndarray
    phase_deg: np.ndarray

    def bandwidth(self) -> float:
        """The first frequency where |T| falls to -3 dB (linear interpolation in dB); NaN if never."""
        m = self.magnitude_db
        below = np.nonzero(m <= -3.0)[0]
        if below.size == 0 or below[0] == 0:
            return float("nan")
        i = below[0]
        f0, f1, m0, m1 = self.freq[i - 1], self.freq[i], m[i - 1], m[i]
        return float(f0 + (-3.0 - m0) * (f1 - f0) / (m1 - m0))


def _fundamental(t: np.ndarray, x: np.ndarray, f: float) -> complex:
    w = 2.0 * math.pi * f
    basis = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)])
    (a, b, _), *_ = np.linalg.lstsq(basis, x, rcond=None)
    return complex(a, b)  # a sin + b cos = Im((a + jb) e^{jwt}) up to a common convention


def frequency_response(device: str, law: str, freqs: Sequence[float], *, gains: dict | None = None,
                       amplitude: float = 1e-3, offset: float = 0.055, friction: float = 0.0,
                       settle_periods: float = 2.0, measure_periods: int = 4, min_settle: float = 0.5,
                       progress: Callable[[float], None] | None = None) -> Response:
    """Stepped-sine closed-loop response r -> sensed position, in lockstep through the frames."""
    if device != "hydraulic":
        raise NotImplementedError("rig sweep measures the servo valve board (position in m)")
    mags, phases = [], []
    for f in freqs:
        if progress is not None:
            progress(f)
        settle = max(min_settle, settle_periods / f)
        duration = settle + measure_periods / f
        ctrl = registry.controller_module(device).Controller(law=law, scenario="test2", **(gains or {}))
        ctrl.scenario = replace(ctrl.scenario, reference=Sine(offset, amplitude, 2.0 * math.pi * f))
        res = run_lockstep(device, law, "test2", duration=duration, controller=ctrl,
                           device_options={"friction": friction, "x0": offset})
        sel = res.t >= res.t[-1] - measure_periods / f
        t, r = res.t[sel], res.monitor["r"][sel]
        y = r + res.monitor["e"][sel]
        ratio = _fundamental(t, y, f) / _fundamental(t, r, f)
        mags.append(20.0 * math.log10(abs(ratio)))
        phases.append(math.degrees(math.atan2(ratio.imag, ratio.real)))
    return Response(np.asarray(freqs, float), np.array(mags), np.unwrap(np.radians(phases)) * 180 / math.pi)


def linear_plant(offset: float = 0.055, params: object | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the servo valve plant linearised at rest at ``offset``, state (xp, vp, P1, P2, xv, xvd)."""
    from firmware_sim.hydraulic.params import NOMINAL
    from firmware_sim.hydraulic.plant import dynamics, initial_state

    p = params or replace(NOMINAL, Fc=0.0)
    x0 = np.array(initial_state(p, offset), float)
    scale = np.array([1e-6, 1e-5, 1e1, 1e1, 1e-4, 1e-1])  # a small step per state, in its own unit
    A = np.zeros((6, 6))
    for j in range(6):
        d = np.zeros(6)
        d[j] = scale[j]
        A[:, j] = (np.array(dynamics(0, x0 + d, 0.0, p)) - np.array(dynamics(0, x0 - d, 0.0, p))) / (2 * scale[j])
    B = ((np.array(dynamics(0, x0, 1e-4, p)) - np.array(dynamics(0, x0, -1e-4, p))) / 2e-4).reshape(6, 1)
    return A, B


def linearised_response(freqs: Sequence[float], kp: float, ki: float, *, offset: float = 0.055,
                        params: object | None = None) -> Response:
    """Closed-loop r -> y of the discrete PI on the ZOH-discretised linear plant (module docstring)."""
    from scipy.linalg import expm

    A, B = linear_plant(offset, params)
    n = A.shape[0]
    M = expm(np.block([[A, B], [np.zeros((1, n + 1))]]) * DT)
    Ad, Bd = M[:n, :n], M[:n, n:]
    C = np.zeros((1, n))
    C[0, 0] = 1.0
    mags, phases = [], []
    for f in freqs:
        z = np.exp(1j * 2 * math.pi * f * DT)
        G = (C @ np.linalg.solve(z * np.eye(n) - Ad, Bd))[0, 0]
        K = kp + ki * DT * z / (z - 1.0)
        T = K * G / (1.0 + K * G)
        mags.append(20.0 * math.log10(abs(T)))
        phases.append(math.degrees(np.angle(T)))
    return Response(np.asarray(freqs, float), np.array(mags), np.unwrap(np.radians(phases)) * 180 / math.pi)


class Decimated:
    """A controller that runs its law every ``n``-th sensor frame and holds the command between.

    Emulates a slower control board (1000 / n Hz) on the rig's 1 kHz frames: the law sees
    a sample every n ms and its dt is n ms (the adapters derive dt from the tick gap).
    """

    def __init__(self, inner: object, n: int) -> None:
        self.inner, self.n = inner, n
        self._cmd: dict[str, float] = {}

    def reset(self) -> None:
        self.inner.reset()
        self._cmd = {}

    def step(self, sensors: dict, k: int) -> dict[str, float]:
        if not self._cmd or k % self.n == 0:
            self._cmd = self.inner.step(sensors, k)
        return dict(self._cmd)

    def monitor(self) -> dict[str, float]:
        return self.inner.monitor()

    def __getattr__(self, name: str):  # dt, law, ... of the wrapped adapter
        return getattr(self.inner, name)


CONDITIONS: dict[str, tuple[str, tuple[float, ...]]] = {
    # name -> (what the value is, the coarse grid); the rig's own condition is in each grid
    "noise": ("LVDT noise std (um)", (0.0, 5.0, 10.0, 20.0, 40.0)),
    "valve": ("valve natural frequency (Hz)", (50.0, 100.0, 141.2, 250.0, 500.0)),
    "friction": ("Coulomb seal friction (N)", (0.0, 10.0, 20.0, 40.0, 80.0)),
    "spread": ("parameter spread (+- fraction, seed 1)", (0.0, 0.1, 0.2, 0.3)),
    "rate": ("control rate (Hz)", (1000.0, 500.0, 250.0)),
}


def condition_run(law: str, gains: dict, condition: str, value: float, *, scenario: str = "test2",
                  duration: float = 4.0) -> dict[str, float]:
    """One hydraulic run of ``law`` under ``condition`` = ``value``: IAPE and IMSE after the skip."""
    from firmware_sim.hydraulic.params import NOMINAL
    from rig.metrics import tracking_indices

    opts: dict = {}
    params = None
    seed = 0
    ctrl = registry.controller_module("hydraulic").Controller(law=law, scenario=scenario, **gains)
    if condition == "noise":
        opts = {"noise": value > 0, "noise_std": value * 1e-6}
    elif condition == "valve":
        params = replace(NOMINAL, wv=2 * math.pi * value)
    elif condition == "friction":
        opts = {"friction": value}
    elif condition == "spread":
        opts, seed = {"spread": value}, 1
    elif condition == "rate":
        ctrl = Decimated(ctrl, int(round(1000.0 / value)))
    else:
        raise ValueError(f"unknown condition {condition!r}; known: {', '.join(CONDITIONS)}")
    res = run_lockstep("hydraulic", law, scenario, seed=seed, duration=duration, device_options=opts,
                       params=params, controller=ctrl)
    skip = registry.scenarios("hydraulic")[scenario].skip
    ind = tracking_indices("hydraulic", res.t, res.monitor, res.commands, skip=skip)
    if res.firmware.fail_safe:
        ind = {**ind, "IAPE": float("inf"), "IMSE": float("inf")}
    return ind


def condition_sweep(contestants: dict[str, tuple[str, dict]], conditions: Sequence[str] | None = None,
                    progress: Callable[[str], None] | None = None) -> dict[str, dict[str, list[dict]]]:
    """condition -> contestant label -> indices per grid value (``CONDITIONS``)."""
    out: dict[str, dict[str, list[dict]]] = {}
    for cond in conditions or CONDITIONS:
        out[cond] = {}
        for label, (law, gains) in contestants.items():
            if progress is not None:
                progress(f"{cond}: {label}")
            out[cond][label] = [condition_run(law, gains, cond, v) for v in CONDITIONS[cond][1]]
    return out


def barrier_region(laws: Sequence[str], loads: Sequence[float], transitions: Sequence[float], *,
                   setpoint: float = 1.7, duration: float = 20.0,
                   progress: Callable[[str], None] | None = None) -> dict[str, np.ndarray]:
    """Electrostatic: min margin to an insulating layer (g0; 0 = contact) per law, load x transition.

    The task of ``sp1.7-load`` with its load (fraction of the spring force at full gap, toward
    the bottom electrode, unmodelled) and its quintic transition time (tau) varied.
    """
    from controllers.references import SetPoints
    from rig.states import FaultCode

    layer = 0.1
    out: dict[str, np.ndarray] = {}
    for law in laws:
        grid = np.zeros((len(loads), len(transitions)))
        for i, load in enumerate(loads):
            for j, tr in enumerate(transitions):
                if progress is not None:
                    progress(f"{law} load {load} transition {tr}")
                ctrl = registry.controller_module("electrostatic").Controller(law=law, scenario="sp1.7-load")
                ctrl.scenario = replace(ctrl.scenario, reference=SetPoints(1.0, (setpoint,), 100.0, tr))
                opts = {"disturbance": "step", "disturbance_amplitude": load}
                if law.endswith("-of"):
                    opts["sense_velocity"] = False
                res = run_lockstep("electrostatic", law, "sp1.7-load", seed=1, duration=duration,
                                   device_options=opts, controller=ctrl)
                if FaultCode.ELECTRODE_CONTACT in res.firmware.faults:
                    continue  # margin 0
                x1 = res.truth["x1"]
                grid[i, j] = float(min((x1 - layer).min(), (2.0 - layer - x1).min()))
        out[law] = grid
    return out
