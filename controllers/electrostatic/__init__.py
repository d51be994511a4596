"""Electrostatic microactuator: the laws' adapter to the frame protocol, laws, scenarios.

Units: the laws work in x1 = x/g0 and tau = w0 t with the NOMINAL design constants
G0, W0 (what the engineer knows; the plant's true values may differ).  One tick is
DT = 1e-2 of tau (the device's dt: slow motion by about 7,250).  The laws' input v
is docs/models.md's aggregate u at the nominal input gain B0:
v = B0 (Vb^2/(2 - x1)^2 - Va^2/x1^2), so that x1'' = ... + beta v with beta = 1 nominally.

Allocation (eq. 23): one non-zero voltage at a time.  By eq. (2)-(3) Vb (bottom
electrode) pulls x up toward 2 g0, so v > 0 -> Vb = (2 - x1) sqrt(v/B0), Va = 0;
v < 0 -> Va = x1 sqrt(-v/B0), Vb = 0.  Saturation: the law clips v to what 0..V_MAX
can give at the measured x1 (:func:`limits`), so both voltages always stay in range
and the output-feedback filters see the v actually applied.
"""

from __future__ import annotations

import math
from dataclasses import fields, replace
from typing import Any, Mapping

from controllers.electrostatic.laws import BlfFullState, Gains, QuadFullState
from controllers.electrostatic.observer import BlfOutputFeedback, QuadOutputFeedback
from controllers.references import Constant, SetPoints, Sine
from controllers.scenario import Scenario

# Design constants the engineer knows (nominal; firmware_sim's parameter file holds the
# plant's own numbers, which a controller may not import: docs/ARCHITECTURE.md layers).
G0 = 2e-6                  # nominal gap, m
W0 = math.sqrt(1.0 / 1.9e-10)  # nominal sqrt(k/m), rad/s
D_G0 = 0.1                 # insulating layer / gap
B0 = 8.854e-12 * 4e-8 / (2.0 * 1.0 * 8e-18)  # eps A / (2 k g0^3): scaled force per V^2
A2_NOMINAL = 1.1e-22 / (2.0 * 1.9e-10 * W0 * 8e-18)  # xi / (2 m w0 g0^3)
NOMINAL = (1.0, A2_NOMINAL, 1.0)  # (a1, a2, beta)
V_MAX = 20.0               # drive range per electrode, V
DT = 1e-2                  # model time per tick: the device's dt
Y_GUARD = 0.02             # measured x1 kept inside (Y_GUARD, 2 - Y_GUARD) (no 1/0)
_Y_TOP = 2.0 - Y_GUARD
_V_SCALE = G0 * W0         # m/s per unit of x2

LAWS = {"blf-fs": BlfFullState, "blf-of": BlfOutputFeedback,
        "quad-fs": QuadFullState, "quad-of": QuadOutputFeedback}
DEFAULT_LAW = "blf-of"
# Per-family gains [rec] (the paper's were lost): full state adapts faster (gamma dt = 0.1,
# its regressors are O(1)); barrier and quadratic laws of a family share every gain.
LAW_DEFAULTS: dict[str, dict[str, float]] = {"blf-fs": {"gamma": 10.0}, "quad-fs": {"gamma": 10.0},
                                             "blf-of": {}, "quad-of": {}}


def limits(y: float) -> tuple[float, float]:
    """(v_min, v_max) reachable at x1 = y with 0..V_MAX on one electrode."""
    y = min(max(y, Y_GUARD), 2.0 - Y_GUARD)
    return -B0 * V_MAX ** 2 / (y * y), B0 * V_MAX ** 2 / ((2.0 - y) ** 2)


def allocate(v: float, y: float) -> tuple[float, float]:
    """Eq. (23): v -> (Va, Vb) with one non-zero voltage, each within 0..V_MAX."""
    y = min(max(y, Y_GUARD), 2.0 - Y_GUARD)
    if v >= 0.0:
        return 0.0, min(V_MAX, (2.0 - y) * math.sqrt(v / B0))
    return min(V_MAX, y * math.sqrt(-v / B0)), 0.0


def _barrier_options(lo: float, hi: float) -> dict[str, float]:
    """ka = yd_min - d/g0, kb = (2 - d/g0) - yd_max (docs/models.md, Assumption 1)."""
    return {"ka": lo - D_G0, "kb": 2.0 - D_G0 - hi}


def _setpoint(sp: float, transition: float = 10.0, hold: float = 100.0) -> Scenario:
    return Scenario(name=f"sp{sp}", reference=SetPoints(1.0, (sp,), hold, transition), duration=hold,
                    description=f"regulation from x1 = 1 to {sp} by a quintic transition of "
                                f"{transition} tau (paper section VI)",
                    law_options=_barrier_options(min(1.0, sp), max(1.0, sp)), skip=transition)


_SINE = Sine(1.0, 0.6, 0.5)
_NOISE_MARGIN = 0.1  # delta of eq. (54) [rec]: 10 x the largest noise n, well above the filtered spread


def _noise(n: float) -> Scenario:
    return Scenario(name=f"noise{n}", reference=_SINE, duration=100.0,
                    description=f"sine tracking with measurement noise {n} * uniform(-1, 1) on x1, "
                                "low-pass filtered, barrier narrowed by eq. (54)",
                    device_options={"noise": True, "noise_level": n},
                    law_options={**_barrier_options(0.4, 1.6), "lowpass": 0.02, "margin": _NOISE_MARGIN},
                    skip=20.0)


SCENARIOS: dict[str, Scenario] = {
    **{s.name: s for s in (_setpoint(0.3), _setpoint(0.6), _setpoint(1.4), _setpoint(1.7))},
    "setpoints": Scenario(name="setpoints", reference=SetPoints(1.0, (0.3, 0.6, 1.4, 1.7), 100.0, 10.0),
                          duration=400.0, description="the four set points in turn, 100 tau each",
                          law_options=_barrier_options(0.3, 1.7), skip=10.0),
    "sine": Scenario(name="sine", reference=_SINE, duration=100.0,
                     description="tracking x1 = 1 + 0.6 sin(0.5 tau)",
                     law_options=_barrier_options(0.4, 1.6), skip=20.0),
    "noise0.005": _noise(0.005),
    "noise0.01": _noise(0.01),
    # contrast: an aggressive transition to 1.7 (quintic in 1 tau) under an unmodelled constant
    # load pushing the plate toward the bottom electrode (0.2 of the spring force at full gap)
    "sp1.7-fast": _setpoint(1.7, transition=1.0),
    "sp1.7-load": replace(_setpoint(1.7, transition=1.0), name="sp1.7-load",
                          description="fast transition to 1.7 with a constant load 0.2 toward the "
                                      "bottom electrode (unmodelled): the barrier's contrast task",
                          device_options={"disturbance": "step", "disturbance_amplitude": 0.2}),
    "hold": Scenario(name="hold", reference=Constant(1.0), duration=50.0,
                     description="hold the plate at g0", law_options=_barrier_options(1.0, 1.0)),
}
DEFAULT_SCENARIO = "sine"

_GAIN_KEYS = {f.name for f in fields(Gains)}


class Controller:
    """A law in scaled units behind the ES_Command / ES_Sensors signals."""

    dt = DT

    def __init__(self, law: str = DEFAULT_LAW, scenario: str = DEFAULT_SCENARIO,
                 **explicit_options: Any) -> None:
        if law not in LAWS:
            raise ValueError(f"electrostatic law {law!r} unknown; expected one of {sorted(LAWS)}")
        if scenario not in SCENARIOS:
            raise ValueError(f"electrostatic scenario {scenario!r} unknown; expected one of {sorted(SCENARIOS)}")
        self.scenario = SCENARIOS[scenario]
        options: dict[str, Any] = {**LAW_DEFAULTS[law], **self.scenario.law_options, **explicit_options}
        for key in options:
            if key not in _GAIN_KEYS:
                raise ValueError(f"electrostatic law option {key!r} unknown; expected one of {sorted(_GAIN_KEYS)}")
        self.law_name = law
        self.gains = replace(Gains(), **options)
        self.law = LAWS[law](self.gains, NOMINAL, limits)
        self._volts: tuple[float, float] | None = None  # (Va, Vb) of the last step

    def reset(self) -> None:
        self.law.reset()
        self._volts = None

    def step(self, sensors: Mapping[str, float], k: int) -> dict[str, float]:
        """ES_Sensors at tick k -> ES_Command voltages (Va, Vb in V, within 0..V_MAX)."""
        # a reading inside an insulating layer is impossible; clamp so that 1/x1 stays finite
        y = min(max(sensors["Gap"] / G0, Y_GUARD), _Y_TOP)
        x2 = sensors.get("Velocity", 0.0) / _V_SCALE
        v = self.law.step((y, x2), self.scenario.reference(k * DT), DT)
        va, vb = self._volts = allocate(v, y)
        return {"Va": va, "Vb": vb}

    def monitor(self) -> dict[str, float]:
        """Reference, tracking error(s), key estimates and voltages of the last step."""
        if self._volts is None:
            return {}
        va, vb = self._volts   # the law's `last` is still that step's
        return {**self.law.last, "Va": va, "Vb": vb}
