"""Fault campaign: every fault kind in lockstep, what detected it, how fast, what reacted.

Each case runs one device in lockstep (:func:`rig.sim.lockstep.run_lockstep`) with
one kind of fault, samples the detection counters of both nodes every tick,
pairs each injected fault with the first detection at or after it (FIFO) for
the latency, and writes the frames on the link plus one event per injected
fault to an MCAP file that it reads back (frames recorded vs on the bus).
Latencies are upper bounds at the 1 ms tick resolution.

The electrostatic study (:func:`electrostatic_study`) is the issue's 200 seeded
runs with 30 % parameter spread, the paper's noise and 1 % frame loss.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from firmware_sim.sensor_faults import FaultySensors, SensorFault, SensorFaultKind
from rig import registry
from rig.sim.campaigns.execute import counter_value, injected_count, latency, record_frames
from rig.faults.specs import FaultInjector, FaultKind, FaultSpec
from rig.sim.lockstep import TICK_S, RunResult, run_lockstep
from rig.protocol import load_protocol
from rig.states import FaultCode

END = math.inf


@dataclass(frozen=True)
class Case:
    """One row: the faults and which counters count their detection."""

    name: str
    detector: str                 # who detects it, for the table
    bus: tuple[FaultSpec, ...] = ()
    sensor: tuple[SensorFault, ...] = ()
    counters: tuple[str, ...] = ()  # "fw.<field>" / "ctl.<field>" / "emcy.<code>" summed
    device_options: tuple[tuple[str, object], ...] = ()  # e.g. sensor noise for the frozen check


@dataclass
class Row:
    """What one case measured."""

    fault: str
    injected: int
    detected: int
    detector: str
    latency_ms: tuple[float, float] | None  # (median, max), None: nothing paired
    reaction: str
    frames_bus: int
    frames_recorded: int
    events_recorded: int
    detail: dict = field(default_factory=dict)


def cases(device: str, start: float = 0.2, end: float = 1.4) -> list[Case]:
    """The campaign's rows for ``device``: faults from ``start`` s (after the boot).

    Rate-driven faults stop at ``end``, so the last one is followed by frames that reveal it.
    """
    p = load_protocol(device)
    s, c = p.sensors.frame_id, p.command.frame_id
    cyclic = frozenset({s, c})
    dev_ids = frozenset({s, p.status.frame_id, p.heartbeat.frame_id, p.emcy.frame_id})
    ctl_ids = frozenset({c, p.nmt.frame_id})
    signal = next(n for n in p.sensors.ranges if n not in ("CRC", "Counter"))
    e2e = "E2E at both nodes"
    return [
        Case("drop 1 %", e2e + " (counter gap)", (FaultSpec(FaultKind.DROP, cyclic, 0.01, start, end),),
             counters=("ctl.sensor_lost", "fw.e2e_lost")),
        Case("corrupt 1 % (1-3 bits)", e2e + " (CRC-8)",
             tuple(FaultSpec(FaultKind.CORRUPT, cyclic, 0.004, start, end, bits=b) for b in (1, 2, 3)),
             counters=("ctl.sensor_crc_errors", "fw.e2e_errors")),
        Case("duplicate 1 %", e2e + " (repeated counter)",
             (FaultSpec(FaultKind.DUPLICATE, cyclic, 0.01, start, end),),
             counters=("ctl.sensor_repeated", "fw.e2e_errors")),
        Case("delay 1.5 ms, 1 %", e2e + " (late counter)",
             (FaultSpec(FaultKind.DELAY, cyclic, 0.01, start, end, delay=0.0015),),
             counters=("ctl.sensor_stale", "fw.e2e_stale")),
        Case("reorder 1 %", e2e + " (late counter)", (FaultSpec(FaultKind.REORDER, cyclic, 0.01, start, end),),
             counters=("ctl.sensor_stale", "fw.e2e_stale")),
        Case("babble 0x001 2 kHz", "recorder (foreign ID); nodes ignore it",
             (FaultSpec(FaultKind.BABBLE, rate=2000, start=start, end=start + 0.5),),
             counters=("rec.babble",)),
        Case("device bus-off 0.5 s", "controller heartbeat timeout; device watchdog",
             (FaultSpec(FaultKind.BUS_OFF, dev_ids, 1.0, start + 0.3, start + 0.8),),
             counters=("ctl.heartbeat_timeouts",)),
        Case("controller bus-off 0.1 s", "device watchdog -> EMCY",
             (FaultSpec(FaultKind.BUS_OFF, ctl_ids, 1.0, start + 0.3, start + 0.4),),
             counters=(f"emcy.{int(FaultCode.WATCHDOG)}",)),
        Case("controller killed", "device watchdog -> EMCY",
             (FaultSpec(FaultKind.BUS_OFF, ctl_ids, 1.0, start + 0.3, END),),
             counters=(f"emcy.{int(FaultCode.WATCHDOG)}",)),
        Case(f"sensor stuck ({signal})", "device plausibility (frozen) -> EMCY 7",
             sensor=(SensorFault(SensorFaultKind.STUCK, signal, start + 0.3, start + 0.6),),
             counters=(f"emcy.{int(FaultCode.SENSOR)}",),
             device_options=(("noise", True),)),  # the frozen check needs a noisy sensor
        Case(f"sensor noise burst ({signal})", "device plausibility (jump) -> EMCY 7",
             sensor=(SensorFault(SensorFaultKind.NOISE, signal, start + 0.3, start + 0.35,
                                 0.05 * (p.sensors.ranges[signal][1] - p.sensors.ranges[signal][0])),),
             counters=(f"emcy.{int(FaultCode.SENSOR)}",)),
        Case(f"sensor bias ({signal}, 1 % FS)", "not detectable by one sensor (tracking offset)",
             sensor=(SensorFault(SensorFaultKind.BIAS, signal, start + 0.3, END,
                                 0.01 * (p.sensors.ranges[signal][1] - p.sensors.ranges[signal][0])),),
             counters=(f"emcy.{int(FaultCode.SENSOR)}",)),
    ]


def _rms(r: RunResult) -> float | None:
    """The run's RMS tracking error (first axis), from rig.metrics."""
    from rig.metrics import tracking_indices
    if not r.k.size:
        return None
    idx = tracking_indices(r.device, r.t, r.monitor, r.commands, skip=0.0)
    return next((v for k, v in idx.items() if k.startswith("RMS")), None)


def _reaction(r: RunResult, base_rms: float | None) -> str:
    fw, ctl = r.firmware, r.node
    parts = []
    if ctl.counters.holds:
        parts.append(f"law held last command x{ctl.counters.holds}")
    if fw.counters.deadline_misses:
        parts.append(f"device held command x{fw.counters.deadline_misses}")
    if fw.fail_safe:
        first = next((k for k, text in fw.events if text.startswith("fail-safe")), None)
        parts.append(f"device fail-safe (latched) at tick {first}")
    if ctl.counters.heartbeat_timeouts:
        parts.append("controller: device lost")
    codes = sorted({code for code, _ in ctl.counters.emcy if code})
    if codes:
        parts.append("EMCY " + ", ".join(FaultCode(c).name for c in codes) + " at controller")
    rms = _rms(r)
    if base_rms and rms is not None:
        parts.append(f"RMS error x{rms / base_rms:.2g} of clean")
    return "; ".join(parts) or "none needed"


def run_case(device: str, case: Case, *, seed: int = 0, seconds: float = 1.5,
             base_rms: float | None = None, workdir: Path | None = None) -> Row:
    """Run one case in lockstep and measure it."""
    injector = FaultInjector(list(case.bus), seed=seed)
    sensors: list[FaultySensors] = []
    det_times: list[float] = []
    last = [0]

    def on_tick(tick: int, fw, node) -> list:
        if case.sensor and not sensors:  # wrap the board's sensors before its first sample
            fw.device = FaultySensors(fw.device, case.sensor, seed=seed)
            sensors.append(fw.device)
        now = sum(counter_value(n, fw, node) for n in case.counters if not n.startswith("rec."))
        det_times.extend([tick * TICK_S] * (now - last[0]))
        last[0] = now
        return []

    r = run_lockstep(device, seed=seed, ticks=int(seconds / TICK_S), faults=injector,
                     keep_frames=True, on_tick=on_tick,
                     device_options=dict(case.device_options) or None)
    injected = [(i.t, i.kind.value, i.frame_id, i.detail) for i in injector.log]
    inj_times = [i.t for i in injector.log]
    if sensors:
        for f in case.sensor:
            injected.append((f.start, f.kind.value, r.firmware.proto.sensors.frame_id,
                             f"{f.signal} {f.start:g}..{f.end:g} s"))
            inj_times.append(f.start)
    n_injected = injected_count(list(case.bus), injector, inj_times if case.sensor else [])
    babble = sum(1 for m in r.frames if any(m.arbitration_id == s.babble_id for s in case.bus
                                            if s.kind == FaultKind.BABBLE))
    detected = len(det_times)
    if case.counters == ("rec.babble",):  # seen by the recorder: every babble frame is on file
        detected, det_times = int(babble > 0), inj_times[:1]
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        n_rec, n_events = record_frames(r.frames, injected, Path(tmp) / "case.mcap")
    return Row(case.name, n_injected, detected, case.detector, latency(inj_times, det_times),
               _reaction(r, base_rms), len(r.frames), n_rec, n_events,
               detail={"samples_altered": sensors[0].injected if sensors else None,
                       "frames_affected": len(injector.log), "babble_frames": babble})


def run_campaign(device: str, *, seed: int = 0, seconds: float = 1.5,
                 only: Callable[[Case], bool] | None = None) -> list[Row]:
    """Every case for ``device``, with a clean run first (false alarms, baseline error)."""
    clean = run_lockstep(device, seed=seed, ticks=int(seconds / TICK_S), keep_frames=True)
    base = _rms(clean)
    rows = [run_case(device, c, seed=seed, seconds=seconds, base_rms=base)
            for c in cases(device, end=seconds - 0.1) if only is None or only(c)]
    f, n = clean.firmware.counters, clean.node.counters
    false = (f.e2e_errors + f.e2e_lost + f.e2e_stale + f.watchdog_trips + n.sensor_lost
             + n.sensor_crc_errors + n.sensor_repeated + n.sensor_stale + n.heartbeat_timeouts)
    rows.insert(0, Row("none (clean run)", 0, false, "false alarms of every detector", None,
                       "-", len(clean.frames), len(clean.frames), 0))
    return rows


def format_rows(rows: list[Row]) -> str:
    head = ("fault", "injected", "detected", "detected by", "latency ms (med/max)", "reaction",
            "frames bus/rec", "fault events")
    body = [(r.fault, str(r.injected), str(r.detected), r.detector,
             "-" if r.latency_ms is None else f"{r.latency_ms[0]:.0f} / {r.latency_ms[1]:.0f}",
             r.reaction, f"{r.frames_bus}/{r.frames_recorded}", str(r.events_recorded)) for r in rows]
    widths = [max(len(x[i]) for x in [head, *body]) for i in range(len(head))]

    def line(cells: list[str]) -> str:
        return "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths)) + " |"

    return "\n".join([line(head), "|" + "|".join("-" * (w + 2) for w in widths) + "|",
                      *map(line, body)])


@dataclass(frozen=True)
class StudyResult:
    runs: int
    contacts: int
    min_margin: float     # min over runs of the distance to an electrode, in x1 = x / g0
    worst_seed: int
    frames_lost: int
    frames_sent: int


def electrostatic_study(runs: int = 200, *, spread: float = 0.3, scenario: str = "noise0.01",
                        noise_level: float = 0.01, loss: float = 0.01, duration: float | None = None,
                        seed0: int = 0) -> StudyResult:
    """Seeded lockstep runs with spread parameters, the paper's noise and frame loss.

    The default task is the paper's noise task: x1 = 1 + 0.6 sin(0.5 tau) with
    measurement noise 0.01, the noise-robust law (low-pass filter, barrier
    narrowed by a safety margin, eq. 54).  The spread covers the dynamics and the
    input gain (``SPREAD_FIELDS``), not the gap geometry that defines the
    constraint.
    """
    contacts, margin, worst, lost, sent = 0, math.inf, seed0, 0, 0
    for seed in range(seed0, seed0 + runs):
        injector = FaultInjector([FaultSpec(FaultKind.DROP, rate=loss)], seed=seed)
        r = run_lockstep("electrostatic", scenario=scenario, seed=seed, duration=duration,
                         device_options={"spread": spread, "noise": noise_level > 0,
                                         "noise_level": noise_level}, faults=injector)
        dev = r.firmware.device
        lo, hi = dev.params.d / dev.scale.g0, (2 * dev.params.g0 - dev.params.d) / dev.scale.g0
        x1 = r.truth["x1"]
        m = float(min((x1 - lo).min(), (hi - x1).min()))
        contacts += int(FaultCode.ELECTRODE_CONTACT in r.firmware.faults or r.truth["contact"].any())
        if m < margin:
            margin, worst = m, seed
        lost += len(injector.log)
        sent += r.firmware.counters.ticks + r.node.counters.commands_sent
    return StudyResult(runs, contacts, margin, worst, lost, sent)


def realtime_row(device: str, seconds: float, out: Path, *, seed: int = 0) -> Row:
    """A short ``rig run`` with drop, corrupt and duplicate faults on both nodes' frames."""
    from rig.realtime.conductor import Rig, RigSettings
    law, scenario = registry.resolve(device, None, None)
    p = load_protocol(device)
    ids = f"{p.sensors.frame_id:#x}+{p.command.frame_id:#x}"
    faults = (f"drop:ids={ids},rate=0.01", f"corrupt:ids={ids},rate=0.01",
              f"duplicate:ids={ids},rate=0.01")
    settings = RigSettings(device=device, law=law, scenario=scenario, duration_s=seconds, seed=seed,
                           watchdog_ms=20, path=out, bus_flags=(), realtime="auto", faults=faults)
    o = Rig(settings).run()
    dev, ctl = o.reports.get("device", {}), o.reports.get("controller", {})
    inj = sum((dev.get("faults_injected") or {}).values()) + sum((ctl.get("faults_injected") or {}).values())
    dc, cc = dev.get("counters", {}), ctl.get("counters", {})
    detected = sum(cc.get(k, 0) for k in ("sensor_lost", "sensor_crc_errors", "sensor_repeated")) \
        + sum(dc.get(k, 0) for k in ("e2e_lost", "e2e_errors"))
    rec = o.reports.get("recorder", {})
    from rig.recording.reader import Truncation, iter_recorded
    from rig.recording.topics import EVENTS_TOPIC
    fault_events = sum(1 for m in iter_recorded(out, topics=(EVENTS_TOPIC,), truncation=Truncation.STOP)
                       if m.decode().kind == "fault")
    # a corrupted frame is counted twice: its CRC error, then the counter gap it leaves
    return Row(f"real time {seconds:g} s: drop+corrupt+dup 1 % each", inj, detected,
               "E2E at both nodes (a corrupted frame counts twice: CRC, then the counter gap)",
               None, f"holds {cc.get('holds', 0)}, device deadline misses {dc.get('deadline_misses', 0)}"
               + ("; problems: " + "; ".join(o.problems) if o.problems else ""),
               int((o.bus_stats or {}).get("frames", -1)), int(rec.get("frames_written", -1)), fault_events,
               detail={"reports": {k: v for k, v in o.reports.items()}})
