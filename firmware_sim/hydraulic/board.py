"""The servo valve board without its bus: cylinder plant, LVDT and pressure sensors, valve drive.

Model time is physical time: each 1 ms tick advances the plant by ``dt = 1e-3`` s
(slow-motion factor 1).  Commands: ``SpoolCmd`` (-1..1 = +-100 % spool = +-10 V).
Sensors: ``Position`` (m, LVDT over 0..0.1), ``P1``, ``P2`` (Pa, 0..4e6), in physical
units and not quantised (the frame codec quantises), clipped to the sensor ranges
as a real transducer saturates.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, replace
from typing import Mapping

from firmware_sim.hydraulic.params import NOMINAL, HydraulicParams
from firmware_sim.hydraulic.plant import HydraulicPlant, initial_state
from rig.errors import ConfigError, FrameError
from rig.states import FaultCode
from firmware_sim.options import FromMapping

FAULT_END_STOP = FaultCode.END_STOP
FAULT_OVER_PRESSURE = FaultCode.OVER_PRESSURE
DISTURBANCES = ("none", "sine", "step")


@dataclass(frozen=True)
class DeviceOptions(FromMapping):
    """What the emulated board does besides the nominal plant (defaults: the paper's rig).

    Attributes:
        beta: bulk modulus, Pa; None keeps the parameters' own (the rig's 1.5e8 by default;
            6e8 is the paper's simulation value).
        noise: add the position sensor noise (the paper's simulation: band-limited white
            noise, i.e. white Gaussian samples at the 1 kHz sample rate).
        noise_std: its standard deviation, m [rec] (no level survived in the text).
        pressure_noise_std: white noise on P1 and P2, Pa (0: none).
        spread: parameter spread fraction (seeded; 0: nominal plant).
        friction: Coulomb friction, N; None keeps the parameters' own (0).
        load: constant load force against extension, N; None keeps the parameters' own (0).
        disturbance: extra force against extension: "none", "sine"
            (amplitude * sin(2 pi freq t)) or "step" (amplitude from t = disturbance_time).
        disturbance_amplitude: N.
        disturbance_freq: Hz (sine).
        disturbance_time: s (step).
        x0: initial piston position, m (at rest, spool centred, pressures holding the load).
        overpressure_fraction: over-pressure fault when a chamber reaches this fraction of Ps.
        substeps: RK4 sub-steps per tick (10 = 1e-4 s; fewer is not accurate enough).
    """

    DEVICE = "hydraulic"

    beta: float | None = None
    noise: bool = False
    noise_std: float = 1e-5
    pressure_noise_std: float = 0.0
    spread: float = 0.0
    friction: float | None = None
    load: float | None = None
    disturbance: str = "none"
    disturbance_amplitude: float = 0.0
    disturbance_freq: float = 1.0
    disturbance_time: float = 0.0
    x0: float = 0.055
    overpressure_fraction: float = 0.995
    substeps: int = 10

    def __post_init__(self) -> None:
        if self.disturbance not in DISTURBANCES:
            raise ConfigError(f"hydraulic option disturbance={self.disturbance!r}: not one of {DISTURBANCES}")
        if self.beta is not None and self.beta <= 0.0:
            raise ConfigError(f"hydraulic option beta={self.beta!r}: must be > 0")
        if self.noise_std < 0.0 or self.pressure_noise_std < 0.0:
            raise ConfigError(f"hydraulic noise levels must be >= 0, got {self.noise_std!r}, "
                              f"{self.pressure_noise_std!r}")
        if not 0.0 <= self.spread < 1.0:
            raise ConfigError(f"hydraulic option spread={self.spread!r}: outside [0, 1)")
        if not 0.0 < self.overpressure_fraction <= 1.0:
            raise ConfigError(f"hydraulic option overpressure_fraction={self.overpressure_fraction!r}: "
                              "outside (0, 1]")
        if self.substeps < 1:
            raise ConfigError(f"hydraulic option substeps={self.substeps!r}: must be >= 1")


class Device:
    """The servo valve board: valve drive, cylinder, LVDT and pressure transducers, limit checks."""

    name = "hydraulic"
    # plausibility: the most a sample can move in one 1 ms tick (firmware_sim.plausibility);
    # the piston reaches ~0.25 m/s, a chamber ~0.4 MPa per ms at full flow
    sensor_step_limits = {"Position": 0.005, "P1": 1.5e6, "P2": 1.5e6}
    dt = 1e-3

    def __init__(self, params: HydraulicParams | None = None, *, seed: int = 0,
                 options: DeviceOptions | None = None) -> None:
        self.options = options or DeviceOptions()
        o = self.options
        base = params or NOMINAL
        base = replace(base, beta=base.beta if o.beta is None else o.beta,
                       Fc=base.Fc if o.friction is None else o.friction,
                       F_load=base.F_load if o.load is None else o.load)
        self.seed = seed
        # Spread drawn once per device from its own stream, so noise does not shift it.
        self.params = base.spread(random.Random(2 * seed), o.spread) if o.spread else base
        self.plant = HydraulicPlant(self.params, self.dt, o.substeps)
        self._noise = random.Random(2 * seed + 1)
        self._threshold = o.overpressure_fraction * self.params.Ps
        self.reset()

    def reset(self) -> None:
        """Back to rest at ``x0``, spool centred, tick 0, noise stream restarted."""
        self.plant.reset(initial_state(self.params, self.options.x0))
        self._noise.seed(2 * self.seed + 1)
        self.u = 0.0
        self.k = 0

    def apply(self, command: Mapping[str, float]) -> None:
        """Hold ``SpoolCmd`` until the next command; the valve amplifier saturates it at +-1."""
        try:
            u = float(command["SpoolCmd"])
        except KeyError:
            raise FrameError(f"hydraulic command lacks SpoolCmd (got {sorted(command)})") from None
        if math.isnan(u):
            raise FrameError("hydraulic SpoolCmd is NaN")
        self.u = -1.0 if u < -1.0 else (1.0 if u > 1.0 else u)

    def fail_safe(self) -> None:
        """Spool to centre: the valve closes (the spool follows its own dynamics)."""
        self.u = 0.0

    def _force(self) -> float:
        o = self.options
        if o.disturbance == "sine":
            return o.disturbance_amplitude * math.sin(2.0 * math.pi * o.disturbance_freq * self.k * self.dt)
        if o.disturbance == "step" and self.k * self.dt >= o.disturbance_time:
            return o.disturbance_amplitude
        return 0.0

    def step(self) -> None:
        """Advance the plant one tick (1 ms) with the held command and disturbance."""
        self.plant.step(self.u, self._force())
        self.k += 1

    def sense(self) -> dict[str, float]:
        """Position and chamber pressures, with the seeded sensor noise, clipped to the ranges."""
        xp, _, P1, P2 = self.plant.x[:4]
        o, p = self.options, self.params
        if o.noise:
            xp += self._noise.gauss(0.0, o.noise_std)
        if o.pressure_noise_std:
            P1 += self._noise.gauss(0.0, o.pressure_noise_std)
            P2 += self._noise.gauss(0.0, o.pressure_noise_std)
        top, pt = p.pos_range, p.p_range
        return {"Position": 0.0 if xp < 0.0 else (top if xp > top else xp),
                "P1": 0.0 if P1 < 0.0 else (pt if P1 > pt else P1),
                "P2": 0.0 if P2 < 0.0 else (pt if P2 > pt else P2)}

    def limit_faults(self) -> set[int]:
        """End stop (3) at 0 or L; over-pressure (4) when a chamber reaches the threshold."""
        xp, _, P1, P2 = self.plant.x[:4]
        faults = set()
        if xp <= 0.0 or xp >= self.params.L:
            faults.add(FAULT_END_STOP)
        if P1 >= self._threshold or P2 >= self._threshold:
            faults.add(FAULT_OVER_PRESSURE)
        return faults

    def truth(self) -> dict[str, float]:
        """The true state, the held command, the disturbance force of the next tick, model time."""
        xp, vp, P1, P2, xv, xvd = self.plant.x
        return {"xp": xp, "vp": vp, "P1": P1, "P2": P2, "xv": xv, "xvd": xvd,
                "u": self.u, "fd": self._force(), "t": self.k * self.dt}


__all__ = ["Device", "DeviceOptions", "FAULT_END_STOP", "FAULT_OVER_PRESSURE"]
