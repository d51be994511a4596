"""A generic board whose plant is an FMI 2.0 co-simulation FMU (fmpy).

The firmware around it (:mod:`rig.nodes.device`) is the same as every
board's: NMT, watchdog, E2E, fail-safe.  This module only maps the board's
signals to the FMU's variables: each tick sets the held command inputs,
advances the FMU by ``dt`` (``fmi2DoStep``) and reads the sensor outputs.

:class:`FmuConfig` says which FMU and which variables; :func:`board` makes the
``Device`` class of one configuration (rig/fmu.py reads the map file).
"""

from __future__ import annotations

import math
import shutil
import time
from dataclasses import dataclass
from typing import Any, Mapping

from firmware_sim.options import FromMapping
from rig.errors import ConfigError, FrameError


@dataclass(frozen=True)
class Channel:
    """One board signal and the FMU variable behind it."""

    signal: str
    variable: str
    minimum: float
    maximum: float
    unit: str = ""
    safe: float = 0.0  # commands: the fail-safe output


@dataclass(frozen=True)
class FmuConfig:
    name: str
    fmu: str
    sensors: tuple[Channel, ...]
    commands: tuple[Channel, ...]
    dt: float = 1e-3               # model time per 1 ms tick: the FMU's communication step
    start_values: tuple[tuple[str, float], ...] = ()  # parameters set before initialisation


@dataclass(frozen=True)
class DeviceOptions(FromMapping):
    """No options of its own: the FMU's parameters are start values in the map."""

    DEVICE = "fmu"


class FmuDevice:
    """The board without its bus, around one FMU instance (``config`` set by :func:`board`)."""

    config: FmuConfig
    name = "fmu"

    def __init__(self, params: Any = None, *, seed: int = 0, options: DeviceOptions | None = None) -> None:
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Slave

        c = self.config
        self.options = options or DeviceOptions()
        self.dt = c.dt
        try:
            md = read_model_description(c.fmu)
        except Exception as exc:  # fmpy raises several types for a missing or broken file
            raise ConfigError(f"cannot read FMU {c.fmu}: {exc}") from exc
        if md.fmiVersion != "2.0" or md.coSimulation is None:
            raise ConfigError(f"{c.fmu}: an FMI 2.0 co-simulation FMU is needed "
                              f"(FMI {md.fmiVersion}, co-simulation: {md.coSimulation is not None})")
        refs = {v.name: v.valueReference for v in md.modelVariables}
        for ch in (*c.sensors, *c.commands):
            if ch.variable not in refs:
                raise ConfigError(f"{c.fmu} has no variable {ch.variable!r} (for {ch.signal}); "
                                  f"it has {', '.join(sorted(refs))}")
        for var, _ in c.start_values:
            if var not in refs:
                raise ConfigError(f"{c.fmu} has no variable {var!r} to start")
        self._sensor_refs = [refs[ch.variable] for ch in c.sensors]
        self._command_refs = [refs[ch.variable] for ch in c.commands]
        self._start = ([refs[v] for v, _ in c.start_values], [float(x) for _, x in c.start_values])
        self._unzipped = extract(c.fmu)
        self._fmu = FMU2Slave(guid=md.guid, unzipDirectory=self._unzipped,
                              modelIdentifier=md.coSimulation.modelIdentifier, instanceName=c.name)
        self._fmu.instantiate()
        self._initialised = False
        self.step_ns_total = 0  # time spent in fmi2DoStep, for the step time per tick
        self.step_ns_max = 0
        self.steps = 0
        self.reset()

    def reset(self) -> None:
        """Back to the FMU's start (fmi2Reset, start values, initialisation), commands safe."""
        if self._initialised:
            self._fmu.reset()
        if self._start[0]:
            self._fmu.setReal(*self._start)
        self._fmu.setupExperiment(startTime=0.0)
        self._fmu.enterInitializationMode()
        self._fmu.exitInitializationMode()
        self._initialised = True
        self.k = 0
        self.u = [ch.safe for ch in self.config.commands]

    def apply(self, command: Mapping[str, float]) -> None:
        """Hold the command signals, clipped to their ranges, until the next command."""
        values = []
        for ch in self.config.commands:
            try:
                v = float(command[ch.signal])
            except KeyError:
                raise FrameError(f"{self.config.name} command lacks {ch.signal} (got {sorted(command)})") from None
            if math.isnan(v):
                raise FrameError(f"{self.config.name} {ch.signal} is NaN")
            values.append(min(max(v, ch.minimum), ch.maximum))
        self.u = values

    def fail_safe(self) -> None:
        self.u = [ch.safe for ch in self.config.commands]

    def step(self) -> None:
        """Set the held inputs and advance the FMU one communication step."""
        self._fmu.setReal(self._command_refs, self.u)
        t0 = time.perf_counter_ns()
        status = self._fmu.doStep(currentCommunicationPoint=self.k * self.dt, communicationStepSize=self.dt)
        spent = time.perf_counter_ns() - t0
        if status not in (None, 0):
            raise FrameError(f"{self.config.fmu}: fmi2DoStep returned status {status} at tick {self.k}")
        self.step_ns_total += spent
        self.step_ns_max = max(self.step_ns_max, spent)
        self.steps += 1
        self.k += 1

    def sense(self) -> dict[str, float]:
        values = self._fmu.getReal(self._sensor_refs)
        return {ch.signal: min(max(v, ch.minimum), ch.maximum) for ch, v in zip(self.config.sensors, values)}

    def limit_faults(self) -> set[int]:
        return set()  # the FMU's own limits are its business; the firmware checks the command ranges

    def truth(self) -> dict[str, float]:
        out = dict(zip((ch.variable for ch in self.config.sensors), self._fmu.getReal(self._sensor_refs)))
        out.update(zip((ch.variable for ch in self.config.commands), self.u))
        out["t"] = self.k * self.dt
        return out

    def step_time_us(self) -> dict[str, float]:
        """fmi2DoStep's wall time per tick: mean and max, microseconds."""
        return {"mean": self.step_ns_total / max(self.steps, 1) / 1e3, "max": self.step_ns_max / 1e3,
                "steps": float(self.steps)}

    def close(self) -> None:
        try:
            self._fmu.terminate()
            self._fmu.freeInstance()
        finally:
            shutil.rmtree(self._unzipped, ignore_errors=True)

    def __del__(self) -> None:
        unzipped = getattr(self, "_unzipped", None)
        if unzipped is not None:
            shutil.rmtree(unzipped, ignore_errors=True)


def board(config: FmuConfig) -> type[FmuDevice]:
    """The ``Device`` class of one FMU configuration."""
    return type("Device", (FmuDevice,), {"config": config, "name": config.name})
