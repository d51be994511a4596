"""One campaign run in lockstep: a pure function of its :class:`RunSpec`.

:func:`run_one` builds the board (drawn parameters), the law (built-in, tuned or
``module:Class``) and the faults, runs them in lockstep, measures the outputs and
judges the criteria.  A failing run (or one asked to) is run again with its frames
kept and comes back with its MCAP recording as bytes, so a worker on another
machine needs no shared disk.
"""

from __future__ import annotations

import importlib
import math
import statistics
import tempfile
import time
from dataclasses import fields, replace
from pathlib import Path
from typing import Any, Iterable

from firmware_sim.sensor_faults import SENSOR_KINDS, FaultySensors, SensorFault, sensor_fault_from_mapping
from rig import devices, registry
from rig.sim.campaigns.spec import RunSpec
from rig.errors import ConfigError
from rig.faults.specs import FaultInjector, FaultKind, FaultSpec, spec_from_mapping
from rig.sim.lockstep import TICK_S, RunResult, run_lockstep
from rig.protocol import load_protocol
from rig.states import FaultCode

# frame names a campaign file may use in a fault's ``frames`` list
FRAMES = ("sensors", "command", "status", "heartbeat", "emcy", "nmt")
EPISODIC = frozenset({FaultKind.BUS_OFF, FaultKind.BABBLE})  # one fault however many frames it touches


def build_faults(device: str, items: Iterable[tuple[tuple[str, Any], ...]]
                 ) -> tuple[list[FaultSpec], list[SensorFault]]:
    """A case's faults: bus specs (``frames = ["sensors", ...]`` names the device's IDs) and sensor faults."""
    proto = load_protocol(device)
    bus, sensor = [], []
    for fault in items:
        m = dict(fault)
        if m.get("kind") in SENSOR_KINDS:
            sensor.append(sensor_fault_from_mapping(m))
            continue
        names = m.pop("frames", ())
        unknown = set(names) - set(FRAMES)
        if unknown:
            raise ConfigError(f"fault frames {sorted(unknown)}: choose from {', '.join(FRAMES)}")
        ids = [getattr(proto, n).frame_id for n in names]
        if ids:
            extra = m.get("ids", ())
            extra = [extra] if isinstance(extra, (int, str)) else list(extra)
            m["ids"] = [*ids, *extra] if not isinstance(m.get("ids"), str) else \
                [*ids, *[x for x in m["ids"].split("+") if x]]
        bus.append(spec_from_mapping(m, registry.device_frame_ids()))
    return bus, sensor


def counter_value(name: str, fw, node) -> int:
    """``fw.<field>``, ``ctl.<field>`` or ``emcy.<code>`` (EMCYs with that code at the controller)."""
    scope, _, attr = name.partition(".")
    if scope == "fw":
        return int(getattr(fw.counters, attr))
    if scope == "emcy":
        return sum(1 for code, _ in node.counters.emcy if code == int(attr))
    return int(getattr(node.counters, attr))


def latency(injected: list[float], detected: list[float]) -> tuple[float, float] | None:
    """(median, max) ms from each injection to the first detection at or after it (FIFO)."""
    pairs, j = [], 0
    for t in sorted(injected):
        while j < len(detected) and detected[j] < t - 1e-9:
            j += 1
        if j == len(detected):
            break
        pairs.append(round((detected[j] - t) * 1e3, 6))  # ms, without float dust
        j += 1
    return (statistics.median(pairs), max(pairs)) if pairs else None


def injected_count(bus: list[FaultSpec], injector: FaultInjector | None, sensor_times: list[float]) -> int:
    if sensor_times:
        return len(sensor_times)
    if injector is None:
        return 0
    if any(s.kind in EPISODIC for s in bus):
        return len({i.kind for i in injector.log})
    return len(injector.log)


def record_frames(frames, injected, path: Path) -> tuple[int, int]:
    """Write the link's frames and one event per injected fault; read back (frames, events)."""
    from rig.recording import McapRecorder
    from rig.recording.reader import Truncation, iter_recorded
    from rig.recording.topics import EVENTS_TOPIC, RAW_TOPIC
    base = 1_000_000_000_000_000_000  # a fixed epoch: lockstep has no wall clock
    items = [(round(m.timestamp * 1e9), 0, m) for m in frames]
    items += [(round(t * 1e9), 1, (kind, fid, text)) for t, kind, fid, text in injected]
    with McapRecorder(path) as rec:
        for t, what, item in sorted(items, key=lambda x: (x[0], x[1])):
            if what == 0:
                rec.write_frame(item, timestamp_ns=base + t)
            else:
                kind, fid, text = item
                rec.write_event("fault", f"injected {kind}", source="campaign",
                                detail={"frame_id": fid, "detail": text}, time_ns=base + t)
    counts = {RAW_TOPIC: 0, EVENTS_TOPIC: 0}
    for m in iter_recorded(path, topics=counts, truncation=Truncation.RAISE):
        counts[m.topic] += 1
    return counts[RAW_TOPIC], counts[EVENTS_TOPIC]


def _nominal(device: str):
    return devices.get(device).nominal_params()


def make_controller(spec: RunSpec):
    """None for a built-in law with its defaults (run_lockstep builds it), else the law object."""
    gains = dict(spec.gains)
    if ":" in spec.controller:
        mod, _, name = spec.controller.partition(":")
        try:
            cls = getattr(importlib.import_module(mod), name)
        except (ImportError, AttributeError) as exc:
            raise ConfigError(f"controller {spec.controller!r}: {exc}") from exc
        return cls(scenario=spec.scenario, **gains)
    if gains:
        return registry.controller_module(spec.device).Controller(spec.controller, spec.scenario, **gains)
    return None


def _margin(device: str, r: RunResult) -> float:
    """Smallest distance to a hard limit over the run: electrode layers (x1 = x / g0), stroke ends (m)."""
    p = r.firmware.device.params
    if device == "electrostatic":
        if r.truth["contact"].any():
            return 0.0
        scale = r.firmware.device.scale.g0
        lo, hi = p.d / scale, (2 * p.g0 - p.d) / scale
        x1 = r.truth["x1"]
        return float(min((x1 - lo).min(), (hi - x1).min()))
    if device == "hydraulic":
        xp = r.truth["xp"]
        return float(min(xp.min(), (p.L - xp).min()))
    return math.nan


def _factors(device: str, params) -> dict[str, float]:
    """Every parameter of this unit that differs from nominal, as a factor on the nominal."""
    nominal = _nominal(device)
    out = {}
    for f in fields(params):
        a, b = getattr(params, f.name), getattr(nominal, f.name)
        if isinstance(a, float) and isinstance(b, float) and b != 0 and a != b:
            out[f"param_{f.name}"] = a / b
    return out


def _once(spec: RunSpec, keep_frames: bool) -> tuple[RunResult, FaultInjector | None, list, list, list]:
    params = None
    if spec.params:
        nominal = _nominal(spec.device)
        params = replace(nominal, **{n: getattr(nominal, n) * f for n, f in spec.params})
    bus, sensor = build_faults(spec.device, spec.faults)
    injector = FaultInjector(bus, seed=spec.seed) if bus else None
    sensors: list[FaultySensors] = []
    det_times: list[float] = []
    counters = [n for n in spec.detect if not n.startswith("rec.")]
    last = [0]

    def on_tick(tick: int, fw, node) -> list:
        if sensor and not sensors:  # wrap the board's sensors before its first sample
            fw.device = FaultySensors(fw.device, sensor, seed=spec.seed)
            sensors.append(fw.device)
        now = sum(counter_value(n, fw, node) for n in counters)
        det_times.extend([tick * TICK_S] * (now - last[0]))
        last[0] = now
        return []

    r = run_lockstep(spec.device, None if ":" in spec.controller else spec.controller, spec.scenario,
                     seed=spec.seed, duration=spec.duration, device_options=dict(spec.device_options) or None,
                     faults=injector, keep_frames=keep_frames or "rec.babble" in spec.detect,
                     on_tick=on_tick if (sensor or counters) else None, params=params,
                     controller=make_controller(spec))
    return r, injector, bus, sensors, det_times


def run_one(spec: RunSpec) -> dict[str, Any]:
    """The run's row (inputs, outputs, pass/fail) and, if it failed or was asked, ``mcap`` bytes."""
    t0 = time.process_time()
    r, injector, bus, sensors, det_times = _once(spec, keep_frames=spec.record)
    fw, node = r.firmware, r.node
    sensor_faults = sensors[0].faults if sensors else []
    sensor_times = [f.start for f in sensor_faults]
    inj_times = [i.t for i in injector.log] if injector else []
    babble = sum(1 for m in r.frames if any(m.arbitration_id == s.babble_id for s in bus
                                            if s.kind == FaultKind.BABBLE))
    detected = len(det_times)
    if "rec.babble" in spec.detect:  # seen by the recorder: every babble frame is on file
        detected, det_times = int(babble > 0), inj_times[:1]
    injected = injected_count(bus, injector, sensor_times)
    lat = latency(sensor_times or inj_times, det_times)
    from rig.metrics import tracking_indices
    skip = registry.scenarios(spec.device)[spec.scenario].skip
    row: dict[str, Any] = {"run": spec.run, "case": spec.case, "seed": spec.seed, "device": spec.device,
                           "controller": spec.controller, "scenario": spec.scenario}
    row.update(_factors(spec.device, fw.device.params))
    row.update(tracking_indices(spec.device, r.t, r.monitor, r.commands, skip=skip) if r.k.size else {})
    fc, nc = fw.counters, node.counters
    row.update({
        "margin": _margin(spec.device, r),
        "contact": bool(FaultCode.ELECTRODE_CONTACT in fw.faults
                        or ("contact" in r.truth and r.truth["contact"].any())),
        "fail_safe": bool(fw.fail_safe),
        "faults_injected": injected,
        "faults_detected": detected,
        "all_detected": injected > 0 and detected >= injected,
        "latency_ms_median": math.nan if lat is None else lat[0],
        "latency_ms_max": math.nan if lat is None else lat[1],
        "frames_affected": len(injector.log) if injector else 0,
        "frames_sent": fc.ticks + nc.commands_sent,
        "false_alarms": (fc.e2e_errors + fc.e2e_lost + fc.e2e_stale + fc.watchdog_trips + nc.sensor_lost
                         + nc.sensor_crc_errors + nc.sensor_repeated + nc.sensor_stale
                         + nc.heartbeat_timeouts) if injected == 0 else 0,
        "holds": nc.holds,
        "deadline_misses": fc.deadline_misses,
        "emcy": ",".join(FaultCode(c).name for c in sorted({c for c, _ in nc.emcy if c})),
    })
    failed = [c.text for c in spec.criteria if not c.holds(row)]
    row["passed"] = not failed
    row["failed"] = "; ".join(failed)
    out: dict[str, Any] = {"row": row}
    if failed or spec.record:
        if not spec.record:  # the same run again, deterministic for its seed, with its frames
            r, injector, bus, sensors, _ = _once(spec, keep_frames=True)
        events = [(i.t, i.kind.value, i.frame_id, i.detail) for i in injector.log] if injector else []
        events += [(f.start, f.kind.value, r.firmware.proto.sensors.frame_id,
                    f"{f.signal} {f.start:g}..{f.end:g} s") for f in (sensors[0].faults if sensors else [])]
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "run.mcap"
            record_frames(r.frames, events, path)
            out["mcap"] = path.read_bytes()
    row["cpu_s"] = time.process_time() - t0  # the only column that is not a function of the spec
    return out
