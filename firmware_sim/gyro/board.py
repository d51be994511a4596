"""The MEMS gyroscope driver ASIC without its bus: plant, drive, pick-off, limit checks.

Model time: one 1 ms tick advances ``dt = 1e-3`` units of tau = w0 t, so the
board runs in slow motion by a factor of 1000 (see :mod:`firmware_sim.gyro.plant`).
The board drives two forces (``ForceX``, ``ForceY``, normalised) and senses the
two proof-mass positions (``PosX``, ``PosY``, in q0 = 1 um); velocities are not
sensed.  Sensor values leave here unquantised: the frame codec quantises them.

The disturbance (``d`` of the paper) is held over each tick: the sine is sampled
at the tick's midpoint, the random kind is drawn once per tick.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import Mapping

from firmware_sim.gyro.params import NOMINAL, GyroParams
from firmware_sim.gyro.plant import State, make_stepper, saturate
from rig.errors import ConfigError, FrameError
from rig.states import FaultCode
from firmware_sim.options import FromMapping

FAULT_COMMAND_RANGE = FaultCode.COMMAND_RANGE
DISTURBANCES = ("none", "sine", "random")
_SQRT3 = math.sqrt(3.0)  # uniform(-sqrt3, sqrt3): zero mean, unit variance


@dataclass(frozen=True)
class DeviceOptions(FromMapping):
    """What the emulated gyroscope board does besides obeying its model.

    Defaults are the paper's first simulation case: sinusoidal disturbance of
    amplitude 10, no sensor noise, nominal parameters, X0 = 0.
    """

    DEVICE = "gyro"
    TUPLES = ("x0",)

    noise: bool = False              # Gaussian pick-off noise on PosX/PosY
    noise_std: float = 1e-4          # its standard deviation, normalised position (1 LSB)
    disturbance: str = "sine"        # "none" | "sine" | "random" (per axis)
    disturbance_amplitude: float = NOMINAL.dist_amplitude
    disturbance_omega: float = NOMINAL.dist_omega
    spread: float = 0.0              # parameter variation f_m: +- fraction on K and D
    substeps: int = 2                # RK4 sub-steps per tick
    x0: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.disturbance not in DISTURBANCES:
            raise ConfigError(f"gyro device option disturbance={self.disturbance!r}: "
                              f"expected one of {DISTURBANCES}")
        for name in ("noise_std", "disturbance_amplitude", "spread"):
            if not getattr(self, name) >= 0.0:
                raise ConfigError(f"gyro device option {name}={getattr(self, name)!r} must be >= 0")
        if not 0.0 <= self.spread < 1.0:
            raise ConfigError(f"gyro device option spread={self.spread!r} must be in [0, 1)")
        if self.substeps < 1:
            raise ConfigError(f"gyro device option substeps={self.substeps!r} must be >= 1")
        if len(self.x0) != 4:
            raise ConfigError(f"gyro device option x0={self.x0!r} needs 4 values [x, y, x', y']")


class Device:
    """The gyroscope board: see :mod:`firmware_sim.gyro.board` and docs/ARCHITECTURE.md."""

    name = "gyro"
    # plausibility: the most a sample can move in one tick (dtau = 1e-3); |q'| stays below ~10
    sensor_step_limits = {"PosX": 0.1, "PosY": 0.1}

    def __init__(self, params: GyroParams | None = None, *, seed: int = 0,
                 options: DeviceOptions | None = None) -> None:
        self.options = options if options is not None else DeviceOptions()
        self.nominal = params if params is not None else NOMINAL
        self.seed = seed
        self.dt = self.nominal.dtau
        # The spread is the board's manufacturing tolerance: drawn once per seed.
        self.params = self.nominal.spread(random.Random(f"gyro-spread-{seed}"), self.options.spread)
        self._step = make_stepper(self.params, self.dt, self.options.substeps)
        self._limit = self.params.drive_limit
        self.reset()

    def reset(self) -> None:
        """Back to X0 at tick 0 with zero drive; the noise and disturbance streams restart."""
        self._state: State = tuple(float(v) for v in self.options.x0)  # type: ignore[assignment]
        self._tick = 0
        self._fx = self._fy = 0.0
        self._dx = self._dy = 0.0
        self._out_of_range = False
        self._noise = random.Random(f"gyro-noise-{self.seed}")
        self._dist = random.Random(f"gyro-disturbance-{self.seed}")

    def apply(self, command: Mapping[str, float]) -> None:
        """Latch ``ForceX``/``ForceY`` (held until the next apply); the drive saturates."""
        try:
            fx, fy = float(command["ForceX"]), float(command["ForceY"])
        except KeyError as exc:
            raise FrameError(f"gyro command lacks signal {exc.args[0]!r}") from exc
        lim = self._limit
        self._out_of_range = not (-lim <= fx <= lim and -lim <= fy <= lim)
        self._fx, self._fy = saturate(fx, lim), saturate(fy, lim)

    def fail_safe(self) -> None:
        """Drive forces to zero: the proof mass rings down on its own damping."""
        self._fx = self._fy = 0.0
        self._out_of_range = False

    def _disturbance(self) -> tuple[float, float]:
        o = self.options
        if o.disturbance == "sine":
            s = o.disturbance_amplitude * math.sin(o.disturbance_omega * (self._tick + 0.5) * self.dt)
            return (s, s)
        if o.disturbance == "random":
            a, r = o.disturbance_amplitude * _SQRT3, self._dist.uniform
            return (a * r(-1.0, 1.0), a * r(-1.0, 1.0))
        return (0.0, 0.0)

    def step(self) -> None:
        """Advance one tick of model time with the held drive plus the disturbance."""
        self._dx, self._dy = self._disturbance()
        self._state = self._step(self._state, self._fx + self._dx, self._fy + self._dy)
        self._tick += 1

    def sense(self) -> dict[str, float]:
        """Pick-off positions (normalised), with seeded Gaussian noise when enabled."""
        x, y = self._state[0], self._state[1]
        if self.options.noise:
            g, s = self._noise.gauss, self.options.noise_std
            x, y = x + g(0.0, s), y + g(0.0, s)
        return {"PosX": x, "PosY": y}

    def limit_faults(self) -> set[int]:
        """{5} while the last command was outside the drive range (not latched), else empty."""
        return {FAULT_COMMAND_RANGE} if self._out_of_range else set()

    def truth(self) -> dict[str, float]:
        """True state, drive and disturbance of the last tick, for tests and reproduction."""
        x, y, vx, vy = self._state
        return {"t": self._tick * self.dt, "x": x, "y": y, "vx": vx, "vy": vy,
                "fx": self._fx, "fy": self._fy, "dx": self._dx, "dy": self._dy}
