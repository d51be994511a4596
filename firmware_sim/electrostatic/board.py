"""The electrostatic microactuator driver board without its bus.

Model time: one 1 ms tick advances ``dt = 1e-2`` of tau = w0 t (w0 = 7.25e4 rad/s),
so the board runs in SLOW MOTION by a factor of about 7,250 (see
:mod:`firmware_sim.electrostatic.plant`).  The board drives the two electrode
voltages ``Va`` (top electrode, pulls the plate up: x smaller) and ``Vb`` (bottom
electrode, pulls it down), 0..20 V each, and senses ``Gap`` (x, m, capacitive)
and, in the full-state configuration only, ``Velocity`` (m/s; else 0).  Sensor
values leave here unquantised: the frame codec quantises them.

Noise (paper section VI-C): ``n * uniform(-1, 1)`` on x1 = x/g0, seeded.
Contact with an electrode latches fault 2 until :meth:`Device.reset`, as damage would.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import Mapping

from firmware_sim.electrostatic.params import NOMINAL, ElectrostaticParams
from firmware_sim.electrostatic.plant import Coefficients, Stepper
from rig.errors import ConfigError
from rig.states import FaultCode
from firmware_sim.options import FromMapping

FAULT_CONTACT = FaultCode.ELECTRODE_CONTACT
FAULT_COMMAND_RANGE = FaultCode.COMMAND_RANGE
DISTURBANCES = ("none", "sine", "step")


@dataclass(frozen=True)
class DeviceOptions(FromMapping):
    """What the emulated board does besides obeying its model (defaults: the paper's case).

    The paper's simulations have no disturbance and, except section VI-C, no noise;
    the plate starts at rest at g0 (x1 = 1).
    """

    DEVICE = "electrostatic"

    sense_velocity: bool = True      # full-state configuration: the board sends Velocity
    noise: bool = False              # n * uniform(-1, 1) on x1
    noise_level: float = NOMINAL.noise_level  # n (docs/models.md [rec]: 0.005 or 0.01)
    disturbance: str = "none"        # "none" | "sine" | "step": a scaled force on x1''
    disturbance_amplitude: float = 0.05
    disturbance_omega: float = 1.0   # rad per unit tau
    spread: float = 0.0              # seeded +- fraction on every uncertain parameter
    x0: float = 1.0                  # initial x1 = x/g0 (at rest)

    def __post_init__(self) -> None:
        if self.disturbance not in DISTURBANCES:
            raise ConfigError(f"electrostatic device option disturbance={self.disturbance!r}: "
                              f"expected one of {DISTURBANCES}")
        for name in ("noise_level", "disturbance_amplitude", "spread"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"electrostatic device option {name}={value!r}: expected >= 0")
        if not self.spread < 1.0:
            raise ConfigError(f"electrostatic device option spread={self.spread!r}: expected < 1")


class Device:
    """The electrostatic driver board: plant + drive stage + pick-off + limit checks."""

    name = "electrostatic"
    # plausibility: the most the gap can move in one tick (dtau = 1e-2, |x1'| < ~5 -> 0.05 g0);
    # the velocity is a derivative signal and changes too fast at this time scale to check
    sensor_step_limits = {"Gap": 4e-7}

    def __init__(self, params: ElectrostaticParams | None = None, *, seed: int = 0,
                 options: DeviceOptions | None = None) -> None:
        self.options = options or DeviceOptions()
        self.seed = seed
        base = params or NOMINAL
        spread = self.options.spread
        # The spread is drawn once per device (a unit), from its own stream.
        self.params = base.spread(random.Random(seed + 0x5EED), spread) if spread else base
        self.scale = NOMINAL  # the nominal g0, w0: the rig's fixed time scale, whatever the unit's parameters
        self.dt = self.params.dtau
        self._stepper = Stepper(Coefficients.of(self.params, self.scale), self.dt)
        self._g0n, self._w0n = self.scale.g0, self.scale.w0
        self.reset()

    def reset(self) -> None:
        """Power-on state: at rest at x0, voltages zero, faults cleared, noise stream restarted."""
        self._x1, self._v1 = self.options.x0, 0.0
        self._va = self._vb = 0.0
        self._contact = 0
        self._range_fault = False
        self._k = 0
        self._rng = random.Random(self.seed)

    def apply(self, command: Mapping[str, float]) -> None:
        """Hold ``Va``, ``Vb`` (V) until the next command; out-of-range values are clipped (fault 5)."""
        vmax = self.params.v_max
        va, vb = float(command["Va"]), float(command["Vb"])
        if not (math.isfinite(va) and math.isfinite(vb)):
            self._range_fault = True  # keep the previous output
            return
        self._range_fault = not (0.0 <= va <= vmax and 0.0 <= vb <= vmax)
        self._va, self._vb = min(max(va, 0.0), vmax), min(max(vb, 0.0), vmax)

    def fail_safe(self) -> None:
        """Both drive voltages to zero: the spring brings the plate back to g0."""
        self._va = self._vb = 0.0

    def step(self) -> None:
        """Advance the plant one tick (dt of model time) with the held voltages."""
        if self._contact:
            self._k += 1
            return  # stuck at the electrode until reset
        force = self._disturbance((self._k + 0.5) * self.dt)
        self._x1, self._v1, self._contact = self._stepper.step(
            self._x1, self._v1, self._va, self._vb, force)
        self._k += 1

    def _disturbance(self, t: float) -> float:
        kind = self.options.disturbance
        if kind == "none":
            return 0.0
        a = self.options.disturbance_amplitude
        return a if kind == "step" else a * math.sin(self.options.disturbance_omega * t)

    def sense(self) -> dict[str, float]:
        """Gap (m) with seeded noise, Velocity (m/s) in the full-state configuration, else 0."""
        opt = self.options
        x1 = self._x1
        if opt.noise:
            x1 += opt.noise_level * self._rng.uniform(-1.0, 1.0)
        vel = self._v1 * self._g0n * self._w0n if opt.sense_velocity else 0.0
        return {"Gap": x1 * self._g0n, "Velocity": vel}

    def limit_faults(self) -> set[int]:
        """Electrode contact (2, latched until reset) and command out of range (5, last command)."""
        faults = set()
        if self._contact:
            faults.add(FAULT_CONTACT)
        if self._range_fault:
            faults.add(FAULT_COMMAND_RANGE)
        return faults

    def truth(self) -> dict[str, float]:
        """True state: x (m), v (m/s), x1, v1 (scaled), held voltages, contact side (-1/0/+1)."""
        return {"x": self._x1 * self._g0n, "v": self._v1 * self._g0n * self._w0n,
                "x1": self._x1, "v1": self._v1, "Va": self._va, "Vb": self._vb,
                "contact": float(self._contact), "t": self._k * self.dt}
