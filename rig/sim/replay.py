"""Replay a recording: back onto a bus with its timing, or offline through a controller.

``onto_bus`` re-sends the recorded frames of one side (the device's, say) at
their original relative times, so a controller under test runs against a
recorded device; it reports how far each send was from its schedule.

``through_controller`` feeds the recorded device frames, in order, to a fresh
controller node and compares the commands it answers with the recorded ones:
bit-identical for the same deterministic controller, a diff summary otherwise.
The same offline pass gives the law's monitor values (reference, error,
estimates) that are not on the bus: :func:`monitor_series`, for viewing; both run the law with
the gains the recorded controller ran (the recording's settings), see :func:`offline_law`.
"""

from __future__ import annotations

import bisect
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping

import can
import numpy as np

from rig import registry
from rig.nodes.controller import ControllerConfig, ControllerNode
from rig.errors import ConfigError, RecordingError
from rig.metrics import standard_tracking
from rig.protocol import DEVICES, load_protocol
from rig.recording.reader import Truncation, frame_to_message, iter_recorded, seconds_to_ns
from rig.recording.topics import EVENTS_TOPIC, RAW_TOPIC
from rig.sim.tune import check_gains, gains_text, load_gains, resolve_with_gains, tuned_controller

SIDES = ("device", "controller")


def read_frames(path: Path, truncation: Truncation = Truncation.RAISE) -> list[can.Message]:
    """Every raw frame of a recording, in order."""
    return [frame_to_message(r.decode()) for r in iter_recorded(path, topics=(RAW_TOPIC,),
                                                                  truncation=truncation)]


def read_settings(path: Path) -> dict:
    """The run settings (device, controller, scenario, ...) from the events channel."""
    for rec in iter_recorded(path, topics=(EVENTS_TOPIC,), truncation=Truncation.STOP):
        ev = rec.decode()
        if ev.kind == "settings" and ev.detail_json:
            try:
                return json.loads(ev.detail_json)
            except ValueError:
                continue
    return {}


def board_settings(settings: Mapping[str, Any], device: str | None) -> dict:
    """The recorded settings of one board: a several-board run (``rig run A B C``) lists its boards
    under ``boards``; ``device`` picks one (None: RecordingError naming them). A one-board
    recording's settings as they are."""
    boards = settings.get("boards")
    if not boards:
        return dict(settings)
    names = [b.get("device") for b in boards]
    if device is None:
        raise RecordingError(f"the recording holds {len(names)} boards ({', '.join(map(str, names))}): "
                             f"pick one with --device")
    for b in boards:
        if b.get("device") == device:
            return {**settings, **b}
    raise RecordingError(f"no board {device} in the recording (its boards: {', '.join(map(str, names))})")


SKIP_KIND = "skip"  # the event rig run writes for the sensor frames its controller did not answer


SKIP_MATCH_NS = 50_000  # below a frame's wire time (>= 47 us at 1 Mbit/s): never a neighbour


def _match_skipped(sensor_ns: list[int], skipped: frozenset[int]) -> frozenset[int]:
    """The recorded sensor frames (ns) the skips name: the nearest to each, within SKIP_MATCH_NS."""
    if not skipped:
        return frozenset()
    order = sorted(sensor_ns)
    out: set[int] = set()
    for t in skipped:
        i = bisect.bisect_left(order, t)
        near = min((order[j] for j in (i - 1, i) if 0 <= j < len(order)), key=lambda x: abs(x - t),
                   default=None)
        if near is not None and abs(near - t) <= SKIP_MATCH_NS:
            out.add(near)
    return frozenset(out)


def read_skipped(path: Path, device: str | None = None) -> frozenset[int]:
    """Bus timestamps (ns) of the sensor frames the recorded controller took without answering.

    They are the controller's own timestamps of those frames; each process turns
    the bus clock into epoch seconds itself, so they may differ from the
    recorder's by microseconds: :func:`through_controller` takes for each the
    nearest recorded sensor frame within :data:`SKIP_MATCH_NS`.  ``device``: only its
    controller's skips (several boards on one bus tick within microseconds of each other).
    """
    out: set[int] = set()
    for rec in iter_recorded(path, topics=(EVENTS_TOPIC,), truncation=Truncation.STOP):
        ev = rec.decode()
        if ev.kind == SKIP_KIND and ev.detail_json:
            try:
                detail = json.loads(ev.detail_json)
                if device is not None and detail.get("device", device) != device:
                    continue
                out.update(seconds_to_ns(float(t)) for t in detail.get("timestamps", ()))
            except (ValueError, TypeError, AttributeError):
                continue
    return frozenset(out)


def detect_device(frames: list[can.Message]) -> str:
    """The device whose sensor frames a recording holds most of."""
    counts = {d: 0 for d in DEVICES}
    sensor_ids = {load_protocol(d).sensors.frame_id: d for d in DEVICES}
    for m in frames:
        if m.arbitration_id in sensor_ids:
            counts[sensor_ids[m.arbitration_id]] += 1
    best = max(counts, key=counts.get)
    if counts[best] == 0:
        raise RecordingError("the recording holds no sensor frame of any known device; "
                             "name the device with --device")
    return best


@dataclass
class ReplayTiming:
    frames: int
    late_p50_us: float
    late_p99_us: float
    late_max_us: float


def onto_bus(frames: list[can.Message], bus: can.BusABC, ids: set[int], *, speed: float = 1.0,
             stop=None) -> ReplayTiming:
    """Send the frames whose ID is in ``ids`` at their recorded relative times."""
    chosen = [m for m in frames if m.arbitration_id in ids and not m.is_error_frame]
    lateness: list[int] = []
    if not chosen:
        return ReplayTiming(0, float("nan"), float("nan"), float("nan"))
    ts0 = chosen[0].timestamp
    t0 = time.perf_counter_ns() + 20_000_000
    for m in chosen:
        if stop is not None and stop.set:
            break
        due = t0 + int((m.timestamp - ts0) / speed * 1e9)
        wait = due - time.perf_counter_ns()
        if wait > 0:
            time.sleep(wait / 1e9)
        lateness.append(time.perf_counter_ns() - due)
        bus.send(can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=m.is_extended_id,
                             is_fd=m.is_fd, bitrate_switch=m.bitrate_switch, is_remote_frame=m.is_remote_frame,
                             dlc=m.dlc))
    late = np.array(lateness) / 1000.0
    return ReplayTiming(len(lateness), float(np.percentile(late, 50)), float(np.percentile(late, 99)),
                        float(late.max()))


@dataclass
class ControllerReplay:
    """The offline pass of a controller over recorded device frames."""

    device: str
    law: str
    scenario: str
    pairs: int = 0             # recorded commands compared with an offline one
    identical: int = 0
    differing: int = 0
    missing: int = 0           # commands on one side with no counterpart on the other
    first_difference: str = ""
    max_abs_diff: dict[str, float] = field(default_factory=dict)
    monitor: list[tuple[int, dict[str, float]]] = field(default_factory=list)  # (log_time_ns, values)

    @property
    def bit_identical(self) -> bool:
        return self.pairs > 0 and self.differing == 0 and self.missing == 0


def through_controller(frames: list[can.Message], device: str, law: str | None = None,
                       scenario: str | None = None, node_id: int | None = None,
                       skipped: frozenset[int] = frozenset(),
                       controller: object | None = None) -> ControllerReplay:
    """Run a controller over the recorded device frames; compare with the recorded commands.

    The controller answers every device frame it takes with at most one
    command, so the n-th command it gives offline is compared with the n-th
    command recorded (whatever the bus timing did to their interleaving).  The
    controller's sign-off (trailing commands with Enable = 0) has no offline
    twin; device frames after the live controller stopped reading are answered
    offline only; neither counts as a difference.  The sensor frames at the bus
    timestamps (ns) in ``skipped`` (:func:`read_skipped`) are taken unanswered,
    as the live controller took them.  ``controller``: the law object to run (default: the
    registry's ``law`` on ``scenario``, e.g. another with tuned gains).
    """
    law, scenario = registry.resolve(device, law, scenario)
    node = ControllerNode(device, controller or registry.make_controller(device, law, scenario),
                          ControllerConfig(node_id=node_id))
    ids = registry.side_ids(device, node_id)
    sensors_id, command_id = node.proto.sensors.frame_id, node.proto.command.frame_id
    result = ControllerReplay(device=device, law=law, scenario=scenario)
    codec = node.proto.command
    recorded = [m for m in frames if m.arbitration_id == command_id and not m.is_extended_id]
    offline: list[tuple[float, can.Message]] = []
    # what the device sent after the recorded controller's last command, nobody answered
    last = max((i for i, m in enumerate(frames) if m.arbitration_id == command_id), default=len(frames))
    skipped = _match_skipped([seconds_to_ns(m.timestamp) for m in frames if m.arbitration_id == sensors_id
                              and not m.is_extended_id], skipped)
    for m in frames[:last]:
        if m.arbitration_id not in ids["device"] or m.is_extended_id:
            continue
        k_before = node.k
        answer = not (skipped and m.arbitration_id == sensors_id and seconds_to_ns(m.timestamp) in skipped)
        offline += [(m.timestamp, r) for r in node.on_message(m, now=m.timestamp, answer=answer)
                    if r.arbitration_id == command_id]
        if m.arbitration_id == sensors_id and node.k != k_before:
            result.monitor.append((int(round(m.timestamp * 1e9)), node.controller.monitor()))
    while recorded and not codec.decode(bytes(recorded[-1].data)).get("Enable"):
        recorded.pop()  # the controller's sign-off (Enable = 0) has no offline twin
    # device frames that reached the bus after the live controller stopped reading are answered
    # offline only: extra offline commands at the end are not differences
    result.missing = max(0, len(recorded) - len(offline))
    for rec, (t, mine) in zip(recorded, offline):
        result.pairs += 1
        if bytes(rec.data) == bytes(mine.data):
            result.identical += 1
            continue
        result.differing += 1
        a, b = codec.decode(bytes(rec.data)), codec.decode(bytes(mine.data))
        for key in a:
            if key not in ("CRC", "Counter"):
                result.max_abs_diff[key] = max(result.max_abs_diff.get(key, 0.0), abs(a[key] - b[key]))
        if not result.first_difference:
            result.first_difference = (f"at t={t:.6f}: recorded {bytes(rec.data).hex()} "
                                       f"vs offline {bytes(mine.data).hex()}")
    return result


@dataclass(frozen=True)
class OfflineLaw:
    """The law that rebuilds a recorded board's controller offline, and whose gains it runs."""

    law: str
    scenario: str
    controller: object
    gains: dict[str, float] | None = None  # None: the law's defaults
    gains_from: str = ""                   # "the recording" or the gains file

    def gains_text(self) -> str:
        return "the law's default gains" if self.gains is None else \
            f"the gains of {self.gains_from}: {gains_text(self.gains)}"


def offline_law(board: Mapping[str, Any], device: str, law: str | None = None, scenario: str | None = None,
                gains_file: Path | None = None, *, where: str) -> OfflineLaw:
    """The registry's ``law`` on ``scenario`` (None: the recorded ones) for rebuilding ``board``
    (:func:`board_settings`) offline, with the gains the recorded controller ran: ``gains_file``'s
    (another device's or law's refused), else the recording's own when ``law`` is the recorded
    one (a recording is a file from anywhere: checked as :func:`rig.sim.tune.check_gains` checks a
    gains file; RecordingError naming ``where`` and the key), else the law's defaults."""
    law, scenario = law or board.get("controller"), scenario or board.get("scenario")
    if gains_file is not None:
        law, scenario, g = resolve_with_gains(device, law, scenario, gains_file)
        return OfflineLaw(law, scenario, tuned_controller(device, law, scenario, g.gains), g.gains,
                          str(gains_file))
    law, scenario = registry.resolve(device, law, scenario)
    recorded = board.get("gains")
    if recorded is None or law != board.get("controller"):
        return OfflineLaw(law, scenario, registry.make_controller(device, law, scenario))
    try:
        gains = check_gains(device, law, recorded, f"{where}: recorded gains of {device}")
    except ConfigError as exc:
        raise RecordingError(str(exc)) from None
    return OfflineLaw(law, scenario, tuned_controller(device, law, scenario, gains), gains, "the recording")


def rebuild(path: Path, *, honour_skips: bool = True, gains_file: Path | None = None
            ) -> list[tuple[OfflineLaw, ControllerReplay]]:
    """Every board's controller of a recorded run, rerun offline over the recorded frames with the
    gains it ran (:func:`offline_law`; ``gains_file``: for its device's board instead).

    ``honour_skips``: leave unanswered the stale sensor frames the live controller
    skipped (the recording's ``skip`` events), as it did; else answer every one, as the
    live view does (it cannot know in real time which frames the controller skipped).
    """
    frames = read_frames(path, Truncation.STOP)
    settings = read_settings(path)
    boards = settings.get("boards") or [settings]  # every board of a several-board run
    devices = [b.get("device") or detect_device(frames) for b in boards]
    theirs = None  # the board the gains file is for: its device's (none's: refused as for the first)
    if gains_file is not None:
        theirs = load_gains(gains_file).device
        theirs = theirs if theirs in devices else devices[0]
    out = []
    for board, device in zip(boards, devices):
        law = offline_law(board, device, gains_file=gains_file if device == theirs else None,
                          where=f"recording {path}")
        replay = through_controller(frames, device, law.law, law.scenario, controller=law.controller,
                                    skipped=read_skipped(path, device) if honour_skips else frozenset())
        out.append((law, replay))
    return out


def monitor_rows(replay: ControllerReplay) -> Iterator[tuple[int, str, dict[str, float]]]:
    """``(log_time_ns, device, values)`` of an offline pass: the law's monitor and the tracking."""
    for t_ns, values in replay.monitor:
        yield t_ns, replay.device, {**values, **standard_tracking(replay.device, values)}


def monitor_series(path: Path, *, honour_skips: bool = True, gains_file: Path | None = None
                   ) -> Iterator[tuple[int, str, dict[str, float]]]:
    """``(log_time_ns, device, values)`` of the recorded run's controller, recomputed offline
    (:func:`rebuild`), for viewing."""
    for _law, replay in rebuild(path, honour_skips=honour_skips, gains_file=gains_file):
        yield from monitor_rows(replay)
