"""The rig from Python, for scripts, notebooks and test suites.

    from rig import Rig
    with Rig("hydraulic", controller=MyLaw()) as rig:
        result = rig.run(seconds=5)
    print(result.summary)                 # the table ``rig run`` prints
    result.indices["IAPE"], result.recording

Two modes, one result:

- ``realtime=False`` (default): lockstep, in this process (:mod:`rig.sim.lockstep`):
  the board's firmware and the controller node exchange the same encoded
  frames as on the bus, on simulated time; deterministic for a seed.  The
  frames are written to the MCAP recording afterwards.
- ``realtime=True``: ``rig run``'s processes on the wall clock
  (:mod:`rig.realtime.conductor`); the controller is then a law name or a
  ``module:Class`` path, since it runs in a process of its own.

``controller`` is a law name of the device, a ``module:Class`` path, a
``hilrig.controllers`` entry point name, or (lockstep) an object with
``reset()``, ``step(sensors, k)`` and ``monitor()`` (docs/controllers.md).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

from rig import devices, registry
from rig.errors import ConfigError

BUS_FAULT_HINT = "bus faults (drop, delay, corrupt, ...) in KIND:key=value form, as `rig run --fault`"


@dataclass
class RunResult:
    """What a run gave: the summary ``rig run`` prints, the indices, the counters, the recording.

    Attributes:
        indices: IAPE, IMSE, RMS per axis and IMSC per command (after ``skip``).
        counters: ``device`` (the firmware's) and ``controller`` (the node's) counters.
        fail_safe: whether the board was in its fail-safe state at any time.
        faults: fault codes the board raised (EMCY).
        recording: the MCAP file (None when no ``out`` was given in lockstep).
        outcome: the :class:`rig.realtime.conductor.RunOutcome` the summary is formatted from.
    """

    device: str
    law: str
    scenario: str
    mode: str
    indices: dict[str, float]
    skip: float
    counters: dict[str, dict[str, Any]]
    fail_safe: bool
    faults: list[int]
    recording: Path | None
    summary: str
    outcome: Any = None
    lockstep: Any = field(default=None, repr=False)  # rig.sim.lockstep.RunResult (series), lockstep only

    @property
    def ok(self) -> bool:
        return self.outcome is None or self.outcome.ok

    @property
    def e2e_errors(self) -> int:
        """CRC and counter errors seen by either node (frames lost are not errors)."""
        dev, ctl = self.counters.get("device", {}), self.counters.get("controller", {})
        return int(dev.get("e2e_errors", 0)) + int(ctl.get("sensor_crc_errors", 0)) + \
            int(ctl.get("status_e2e_errors", 0))

    @property
    def deadline_misses(self) -> int:
        return int(self.counters.get("device", {}).get("deadline_misses", 0))


class Rig:
    """One device with one controller; ``run`` may be called more than once (a new run each time).

    Args:
        device: a device name (built-in, registered, entry point) or ``module:attr`` of a spec.
        controller: see the module docstring; None: the device's default law.
        scenario: the task (None: the device's default).
        seed: noise, disturbance and spread.
        faults: bus fault specs (``"drop:ids=0x181,rate=0.01"``).
        realtime: the wall-clock processes of ``rig run`` instead of lockstep.
        out: a folder or an ``.mcap`` path for the recording; None: a lockstep run records
            nothing, a real-time one records into a temporary folder (the path is in the result).
        device_options: overrides of the scenario's device options.
        cycle: ``"device"`` or ``"sync"``.
    """

    def __init__(self, device: str, controller: Any = None, *, scenario: str | None = None,
                 seed: int = 0, faults: Sequence[str] = (), realtime: bool = False,
                 out: str | os.PathLike | None = None, device_options: dict | None = None,
                 cycle: str = "device", watchdog_ms: int = 20) -> None:
        self.spec = devices.get(device)
        self.device = self.spec.name
        self.controller = controller
        self.seed = seed
        self.faults = tuple(faults)
        self.realtime = realtime
        self.out = None if out is None else Path(out)
        self.device_options = dict(device_options or {})
        self.cycle = cycle
        self.watchdog_ms = watchdog_ms
        law_name = controller if isinstance(controller, str) or controller is None else None
        if realtime and law_name is None and controller is not None:
            raise ConfigError("a controller object runs in lockstep (realtime=False); in real time "
                              "give a law name or module:Class, which rig control imports")
        self.law, self.scenario = registry.resolve(self.device, law_name, scenario)
        if law_name is None and controller is not None:
            self.law = type(controller).__qualname__
        self.results: list[RunResult] = []

    def __enter__(self) -> "Rig":
        return self

    def __exit__(self, *exc: object) -> None:
        return None  # lockstep holds nothing; a real-time run stops its processes before returning

    def run(self, seconds: float | None = None) -> RunResult:
        """Run for ``seconds`` of wall-clock control (1 ms ticks; None: the scenario's length)."""
        result = self._realtime(seconds) if self.realtime else self._lockstep(seconds)
        self.results.append(result)
        return result

    # --- lockstep ---------------------------------------------------------------------------
    def _injector(self):
        if not self.faults:
            return None
        from rig.faults.specs import FaultInjector, parse_fault_flag
        ids = registry.device_frame_ids()
        return FaultInjector([parse_fault_flag(text, ids) for text in self.faults], seed=self.seed)

    def _lockstep(self, seconds: float | None) -> RunResult:
        from rig.nodes.device import FirmwareConfig
        from rig.states import TICK_S
        from rig.sim.lockstep import BOOT_TICKS, run_lockstep
        from rig.metrics import RunningIndices
        from rig.realtime.conductor import RigSettings, RunOutcome
        from rig.realtime.summary import format_summary

        t0 = time.perf_counter()
        obj = self.controller if self.controller is not None and not isinstance(self.controller, str) else None
        if obj is not None:
            obj.reset()
        ticks = None if seconds is None else BOOT_TICKS + int(round(seconds / TICK_S))
        fw_config = FirmwareConfig(watchdog_ticks=self.watchdog_ms)
        r = run_lockstep(self.device, None if obj is not None else self.law, self.scenario, seed=self.seed,
                         device_options=self.device_options, faults=self._injector(), keep_frames=True,
                         ticks=ticks, controller=obj, cycle=self.cycle, firmware_config=fw_config)
        skip = registry.scenarios(self.device)[self.scenario].skip
        running = RunningIndices(self.device, r.dt, skip)
        for i, k in enumerate(r.k):
            running.add(int(k), {key: float(v[i]) for key, v in r.monitor.items()},
                        {key: float(v[i]) for key, v in r.commands.items()})
        indices, used_skip = running.result()
        path = self._record(r.frames) if self.out is not None else None
        dev_counters = asdict(r.firmware.counters)
        node_counters = {k: v for k, v in asdict(r.node.counters).items() if k != "emcy"}
        emcy = sorted({int(code) for code, _ in r.node.counters.emcy if code})
        fail_safe = bool(r.firmware.fail_safe) or _went_fail_safe(text for _k, text in r.firmware.events)
        duration = seconds if seconds is not None else len(r.k) * TICK_S
        settings = RigSettings(device=self.device, law=self.law, scenario=self.scenario,
                               duration_s=duration, seed=self.seed, watchdog_ms=self.watchdog_ms,
                               path=path or Path("(not recorded)"), bus_flags=("lockstep",),
                               faults=self.faults, cycle=self.cycle)
        outcome = RunOutcome(settings, reports={
            "device": {"counters": dev_counters, "timing": {"ticks": dev_counters.get("ticks")}},
            "controller": {"indices": indices, "counters": node_counters},
            "recorder": {"frames_written": len(r.frames)} if path is not None else {}},
            bus_stats={"frames": len(r.frames)}, wall_s=time.perf_counter() - t0)
        return RunResult(self.device, self.law, self.scenario, "lockstep", indices, used_skip,
                         {"device": dev_counters, "controller": node_counters}, fail_safe, emcy, path,
                         _lockstep_summary(format_summary(outcome)), outcome, r)

    def _record(self, frames: list) -> Path:
        from rig.recording.signals import SignalDecoders
        from rig.recording.writer import McapRecorder

        path = self.out if self.out.suffix == ".mcap" else \
            self.out / f"{self.device}-{self.law.replace(':', '.')}-{self.scenario}-seed{self.seed}.mcap"
        if path.exists():
            raise ConfigError(f"{path} exists: a recording is never overwritten")
        meta = {"device": self.device, "law": self.law, "scenario": self.scenario, "mode": "lockstep",
                "seed": str(self.seed), "faults": json.dumps(list(self.faults))}
        decoders = SignalDecoders.for_devices({self.device: self.spec.node_id})
        with McapRecorder(path, decoders=decoders, metadata=meta) as rec:
            for msg in frames:
                rec.write_frame(msg, timestamp_ns=int(round(msg.timestamp * 1e9)))
        return path

    # --- real time --------------------------------------------------------------------------
    def _realtime(self, seconds: float | None) -> RunResult:
        import tempfile

        from rig.realtime.conductor import Rig as Processes, RigSettings
        from rig.realtime.summary import format_summary

        if seconds is None:
            # the scenario's model time in 1 ms ticks of wall time
            seconds = float(registry.scenarios(self.device)[self.scenario].duration) / \
                registry.model_dt(self.device) * 1e-3
        out = self.out if self.out is not None else Path(tempfile.mkdtemp(prefix="hilrig-api-"))
        if out.suffix != ".mcap":
            out.mkdir(parents=True, exist_ok=True)
            out = out / f"{self.device}-{self.law.replace(':', '.')}-{self.scenario}-" \
                        f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}-{len(self.results)}.mcap"
        if self.device_options:
            raise ConfigError("device_options are for lockstep; in real time the scenario's apply")
        settings = RigSettings(device=self.device, law=self.law, scenario=self.scenario,
                               duration_s=seconds, seed=self.seed, watchdog_ms=self.watchdog_ms,
                               path=out, bus_flags=(), realtime="off", faults=self.faults,
                               cycle=self.cycle)
        outcome = Processes(settings).run()
        dev, ctl = outcome.reports.get("device", {}), outcome.reports.get("controller", {})
        counters = {"device": dict(dev.get("counters") or {}), "controller": dict(ctl.get("counters") or {})}
        emcy = sorted({int(e[0]) for e in counters["controller"].pop("emcy", []) if e and e[0]})
        fail_safe = bool((dev.get("final_state") or {}).get("FailSafe")) or \
            _went_fail_safe(dev.get("events") or ())
        return RunResult(self.device, self.law, self.scenario, "realtime", dict(ctl.get("indices") or {}),
                         float(ctl.get("skip", 0.0) or 0.0), counters, fail_safe, emcy, out,
                         format_summary(outcome), outcome)


WALL_CLOCK_ROWS = ("tick lateness", "device work/tick", "bus load")  # no meaning on simulated time


def _lockstep_summary(text: str) -> str:
    lines = [ln for ln in text.splitlines() if not ln.startswith(WALL_CLOCK_ROWS)]
    lines[0] = lines[0].replace("hilrig run:", "hilrig run (lockstep):", 1)
    lines[1] = "-" * len(lines[0])
    return "\n".join(lines)


def _went_fail_safe(events: Any) -> bool:
    """Whether the firmware's event log has it enter fail-safe (its event text, rig/nodes/device.py)."""
    return any("fail-safe:" in text for text in events)
