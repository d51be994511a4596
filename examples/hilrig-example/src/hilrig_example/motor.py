"""A fourth device, outside the package: a DC motor speed board, its PI law and its spec.

Everything hilrig needs to know is the :data:`SPEC` at the bottom; this module is
at once the board's module (``Device``, ``DeviceOptions``) and the laws' module
(``LAWS``, ``SCENARIOS``, ``Controller``), which a spec may also split in two.

Plant: armature voltage V drives the current i (L di/dt = V - R i - Ke w) and
the speed w (J dw/dt = Kt i - b w - T_load), stepped by explicit Euler in
sub-steps of the 1 ms tick (the electrical time constant L / R is 5 ms).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from controllers.references import Constant, Sine, Square
from controllers.scenario import Scenario
from firmware_sim.options import FromMapping
from rig.devices import Axis, DeviceSpec
from rig.errors import FrameError
from rig.states import FaultCode

DT = 1e-3
V_MAX = 24.0
OVER_SPEED = 250.0  # rad/s: the board's speed limit (EndStop fault)


@dataclass(frozen=True)
class MotorParams:
    R: float = 1.0      # ohm
    L: float = 5e-3     # H
    Ke: float = 0.05    # V s / rad
    Kt: float = 0.05    # N m / A
    J: float = 1e-4     # kg m^2
    b: float = 1e-4     # N m s / rad


NOMINAL = MotorParams()


class MotorPlant:
    """Current and speed of the motor; ``step(V, load)`` advances one tick."""

    def __init__(self, p: MotorParams, dt: float = DT, substeps: int = 10) -> None:
        self.p, self.h, self.n = p, dt / substeps, substeps
        self.x = [0.0, 0.0]  # i (A), w (rad/s)

    def step(self, v: float, load: float) -> None:
        p, h = self.p, self.h
        i, w = self.x
        for _ in range(self.n):
            di = (v - p.R * i - p.Ke * w) / p.L
            dw = (p.Kt * i - p.b * w - load) / p.J
            i, w = i + h * di, w + h * dw
        self.x = [i, w]


@dataclass(frozen=True)
class DeviceOptions(FromMapping):
    """load: constant load torque, N m; noise_std: speed sensor noise, rad/s."""

    DEVICE = "motor"

    load: float = 0.0
    noise_std: float = 0.0


class Device:
    """The motor board: H-bridge, motor, encoder and current sensor, an over-speed check."""

    name = "motor"
    dt = DT
    sensor_step_limits = {"Speed": 50.0, "Current": 30.0}

    def __init__(self, params: MotorParams | None = None, *, seed: int = 0,
                 options: DeviceOptions | None = None) -> None:
        self.params = params or NOMINAL
        self.options = options or DeviceOptions()
        self.seed = seed
        self.plant = MotorPlant(self.params)
        self._noise = random.Random(seed)
        self.reset()

    def reset(self) -> None:
        self.plant.x = [0.0, 0.0]
        self._noise.seed(self.seed)
        self.v = 0.0
        self.k = 0

    def apply(self, command: Mapping[str, float]) -> None:
        try:
            v = float(command["Voltage"])
        except KeyError:
            raise FrameError(f"motor command lacks Voltage (got {sorted(command)})") from None
        if math.isnan(v):
            raise FrameError("motor Voltage is NaN")
        self.v = max(-V_MAX, min(V_MAX, v))

    def fail_safe(self) -> None:
        self.v = 0.0  # bridge off

    def step(self) -> None:
        self.plant.step(self.v, self.options.load)
        self.k += 1

    def sense(self) -> dict[str, float]:
        i, w = self.plant.x
        if self.options.noise_std:
            w += self._noise.gauss(0.0, self.options.noise_std)
        return {"Speed": max(-300.0, min(300.0, w)), "Current": max(-30.0, min(30.0, i))}

    def limit_faults(self) -> set[int]:
        return {FaultCode.END_STOP} if abs(self.plant.x[1]) >= OVER_SPEED else set()

    def truth(self) -> dict[str, float]:
        i, w = self.plant.x
        return {"i": i, "w": w, "v": self.v, "t": self.k * DT}


class SpeedPI:
    """PI on the speed error, with anti-windup by clamping the integral at the rail."""

    def __init__(self, kp: float = 0.5, ki: float = 20.0) -> None:
        self.kp, self.ki = kp, ki
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0

    def step(self, w: float, r: float, dt: float) -> float:
        e = r - w
        u = self.kp * e + self.ki * (self.integral + e * dt)
        if -V_MAX < u < V_MAX:
            self.integral += e * dt
        return max(-V_MAX, min(V_MAX, u))


LAWS = {"pi": SpeedPI}
DEFAULT_LAW = "pi"
SCENARIOS = {
    "step": Scenario("step", Square(100.0, 50.0, 1.0), 3.0, "speed steps 50 <-> 150 rad/s", skip=0.2),
    "sine": Scenario("sine", Sine(100.0, 30.0, 2 * math.pi), 3.0, "100 + 30 sin(2 pi t) rad/s", skip=0.2),
    "hold": Scenario("hold", Constant(100.0), 2.0, "100 rad/s against a load", {"load": 0.02}, skip=0.2),
}
DEFAULT_SCENARIO = "step"


class Controller:
    """A motor law wired to the frame protocol's signals (``Speed`` in, ``Voltage`` out)."""

    dt = DT

    def __init__(self, law: str = DEFAULT_LAW, scenario: str = DEFAULT_SCENARIO, **options: Any) -> None:
        self.scenario = SCENARIOS[scenario]
        self.law = LAWS[law](**{**self.scenario.law_options, **options})
        self.reset()

    def reset(self) -> None:
        self.law.reset()
        self._k: int | None = None
        self._monitor: dict[str, float] = {}

    def step(self, sensors: Mapping[str, float], k: int) -> dict[str, float]:
        gap = 1 if self._k is None or k <= self._k else k - self._k
        self._k = k
        r = self.scenario.reference(k * DT)[0]
        w = sensors["Speed"]
        u = self.law.step(w, r, gap * DT)
        self._monitor = {"r": r, "e": w - r, "u": u}
        return {"Voltage": u}

    def monitor(self) -> dict[str, float]:
        return dict(self._monitor)


SPEC = DeviceSpec(
    name="motor", node_id=4, dbc=Path(__file__).with_name("motor.dbc"),
    board=__name__, controllers=__name__, plant=f"{__name__}:MotorPlant", params=f"{__name__}:NOMINAL",
    tracking=(Axis("", "r", "e"),), units="rad/s", product_code=0x100,
    description="DC motor speed board (hilrig example)")
