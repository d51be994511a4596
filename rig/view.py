"""A recording as a Rerun recording with a prepared layout.

Entities (timeline ``time``: seconds since the first message; ``log_time``:
the bus timestamp):

- ``/signals/<device>/<Message>/<Signal>``: every decoded signal, a scalar series;
- ``/tracking/<device>/reference|measured|error|...``: the controller's monitor
  values when a monitor series is given (they are not on the bus);
- ``/bus/load``, ``/bus/load_worst``, ``/bus/frames``: per statistics window;
- ``/timing/<device>/<figure>``: passive loop timing per window (round trip,
  period, jitter, E2E errors, ...);
- ``/events``: rig events as a text log; ``/summary``: the run's statistics.

Bulk data goes through ``rr.send_columns``: one call per series.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from rig.errors import RecordingError
from rig.recording.reader import Truncation, iter_recorded
from rig.recording.topics import EVENTS_TOPIC, TIMING_TOPIC, split_signal_topic

MonitorSeries = Iterable[tuple[int, str, Mapping[str, float]]]
HIDDEN_SIGNALS = ("CRC", "Counter")  # E2E bookkeeping: logged, not plotted
_LEVELS = {"fault": "ERROR", "exit": "WARN", "error": "ERROR", "bad-event": "WARN"}
_BUS_FIELDS = ("bus_load", "bus_load_worst", "frames")


@dataclass
class Series:
    """Columns of one entity origin: bus times (ns) and a value list per key."""

    times: list[int] = field(default_factory=list)
    values: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))

    def add(self, t: int, row: Mapping[str, float]) -> None:
        """Append one row; a key missing from earlier rows is NaN there."""
        n = len(self.times)
        self.times.append(t)
        for key, value in row.items():
            column = self.values[key]
            column.extend([np.nan] * (n - len(column)))  # a key absent so far
            column.append(float(value))


@dataclass
class _Loaded:
    series: dict[str, Series] = field(default_factory=lambda: defaultdict(Series))
    roles: dict[str, dict[str, str]] = field(default_factory=lambda: defaultdict(dict))
    events: list[tuple[int, str, str]] = field(default_factory=list)
    run_rows: list[dict] = field(default_factory=list)
    t0: int | None = None


def _load(mcap_path: str | os.PathLike, monitor: MonitorSeries | None) -> _Loaded:
    out = _Loaded()
    for rec in iter_recorded(mcap_path, truncation=Truncation.STOP):
        t = rec.log_time_ns
        out.t0 = t if out.t0 is None else min(out.t0, t)
        dev_msg = split_signal_topic(rec.topic)
        if dev_msg is not None:
            device, message = dev_msg
            out.roles[device][role_of(message)] = message
            msg = rec.decode()
            out.series[f"/signals/{device}/{message}"].add(
                t, _zeros(msg))
        elif rec.topic == EVENTS_TOPIC:
            ev = rec.decode()
            source = f"[{ev.source}] " if ev.source else ""
            detail = "" if ev.detail_json in ("", "{}") else f"  {ev.detail_json}"
            out.events.append((ev.time_ns or t, ev.kind, f"{source}{ev.kind}: {ev.text}{detail}"))
        elif rec.topic == TIMING_TOPIC:
            row = {f.name: v for f, v in rec.decode().ListFields()}
            if row.get("scope") == "run":
                out.run_rows.append(row)
                continue
            origin, numbers = timing_series(row)
            out.series[origin].add(t, numbers)
    if out.t0 is None:
        raise RecordingError(f"recording {mcap_path} holds no messages")
    for t, device, values in monitor or ():
        row = dict(values)
        if "error" not in row and "reference" in row and "measured" in row:
            row["error"] = row["reference"] - row["measured"]
        out.series[f"/tracking/{device}"].add(int(t), row)
    return out


def role_of(message: str) -> str:
    """The role of a message from its name: ``HYD_Sensors`` -> ``sensors``."""
    return message.rsplit("_", 1)[-1].lower()


def timing_series(row: Mapping[str, object]) -> tuple[str, dict[str, float]]:
    """A ``/rig/timing`` window row as ``(origin, numbers)``: ``/timing/<device>`` or ``/bus``."""
    numbers = {k: float(v) for k, v in row.items()
               if isinstance(v, (int, float)) and not k.endswith("_ns")}
    device = row.get("device")
    if device:
        return f"/timing/{device}", numbers
    return "/bus", {k: numbers.get(k, 0.0) for k in _BUS_FIELDS}


def _zeros(msg) -> dict[str, float]:
    """proto3 leaves fields equal to 0 out of ``ListFields``: put them back."""
    return {f.name: 0.0 for f in msg.DESCRIPTOR.fields} | {
        f.name: v for f, v in msg.ListFields()}


def blueprint(roles: Mapping[str, Mapping[str, str]], tracked: Iterable[str] = ()):
    """The prepared layout: a tab per device (``roles``: device -> role -> message name).

    ``tracked``: the devices with ``/tracking/<device>`` series (reference vs
    measured and tracking error views); the others show the measured output.
    """
    import rerun.blueprint as rrb

    tracked = set(tracked)

    def plot(origin: str, name: str, hide: bool = True) -> "rrb.TimeSeriesView":
        lines = [f"+ {origin}/**"] + ([f"- {origin}/{s}" for s in HIDDEN_SIGNALS] if hide else [])
        return rrb.TimeSeriesView(origin=origin, contents=lines, name=name)

    tabs = []
    for device, device_roles in sorted(roles.items()):
        sig = f"/signals/{device}"
        track = device in tracked
        views = [plot(f"/tracking/{device}" if track else f"{sig}/{device_roles.get('sensors', '')}",
                      "reference vs measured" if track else "measured output")]
        if track:
            views.append(rrb.TimeSeriesView(origin=f"/tracking/{device}", name="tracking error",
                                            contents=[f"+ /tracking/{device}/error*"]))
        views.append(plot(f"{sig}/{device_roles.get('command', '')}", "control inputs"))
        views.append(plot(f"{sig}/{device_roles.get('status', '')}", "device state"))
        views.append(plot(f"/timing/{device}", "loop timing", hide=False))
        tabs.append(rrb.Vertical(*views, name=device))
    side = rrb.Vertical(plot("/bus", "bus load", hide=False),
                        rrb.TextLogView(origin="/events", name="events"),
                        rrb.TextDocumentView(origin="/summary", name="summary"))
    main = rrb.Tabs(*tabs) if tabs else rrb.TextLogView(origin="/events", name="events")
    return rrb.Blueprint(rrb.Horizontal(main, side, column_shares=[3, 1]),
                         collapse_panels=False)


def _blueprint(loaded: _Loaded):
    return blueprint(loaded.roles, {o.rsplit("/", 1)[-1] for o in loaded.series
                                    if o.startswith("/tracking/")})


def _time_index(times_ns: Iterable[int], t0: int) -> list:
    """The two timelines: ``time`` (seconds since ``t0``) and ``log_time`` (the bus timestamp)."""
    import rerun as rr

    times = np.asarray(times_ns, dtype=np.int64)
    return [rr.TimeColumn("time", duration=(times - t0) / 1e9),
            rr.TimeColumn("log_time", timestamp=times.astype("datetime64[ns]"))]


def send_series(rec, origin: str, series: Series, t0: int) -> dict[str, int]:
    """One ``send_columns`` per key of ``series``, as ``<origin>/<key>``; rows per entity."""
    import rerun as rr

    rows: dict[str, int] = {}
    n = len(series.times)
    if n == 0:
        return rows
    index = _time_index(series.times, t0)
    for key, values in series.values.items():
        column = np.asarray(values + [np.nan] * (n - len(values)), dtype=np.float64)
        entity = f"{origin}/{key}"
        rec.send_columns(entity, indexes=index, columns=rr.Scalars.columns(scalars=column))
        rows[entity] = n
    return rows


def send_events(rec, events: list[tuple[int, str, str]], t0: int) -> int:
    """``(time_ns, kind, text)`` rows to ``/events`` as a text log; returns the row count."""
    import rerun as rr

    if events:
        rec.send_columns("/events", indexes=_time_index([t for t, _, _ in events], t0),
                         columns=rr.TextLog.columns(text=[text for _, _, text in events],
                                                    level=[_LEVELS.get(k, "INFO") for _, k, _ in events]))
    return len(events)


def _send(rec, loaded: _Loaded) -> dict[str, int]:
    import rerun as rr

    rows: dict[str, int] = {}
    t0 = loaded.t0 or 0
    for origin, series in loaded.series.items():
        rows.update(send_series(rec, origin, series, t0))
    if loaded.events:
        rows["/events"] = send_events(rec, loaded.events, t0)
    if loaded.run_rows:
        text = "\n".join(json.dumps(r, default=float) for r in loaded.run_rows)
        rec.log("/summary", rr.TextDocument(text), static=True)
    return rows


def build_rrd(mcap_path: str | os.PathLike, rrd_path: str | os.PathLike, *,
              monitor: MonitorSeries | None = None) -> dict[str, int]:
    """Write ``rrd_path`` from a recording, with the prepared layout.

    Args:
        mcap_path: a recording (a truncated one is read up to the damage).
        rrd_path: the ``.rrd`` to write.
        monitor: ``(log_time_ns, device, values)`` of the controller's
            monitor (reference, measured, error, ...), e.g. from
            ``rig.replay.monitor_series``; logged under ``/tracking``.

    Returns:
        Rows written per entity path.
    """
    import rerun as rr

    loaded = _load(mcap_path, monitor)
    rec = rr.RecordingStream("hilrig", recording_id=Path(mcap_path).stem)
    try:
        rec.save(os.fspath(rrd_path), default_blueprint=_blueprint(loaded))
        rows = _send(rec, loaded)
        rec.flush()
    finally:
        rec.disconnect()
    return rows


def open_viewer(*targets: str | os.PathLike, port: int | None = None) -> subprocess.Popen:
    """Start the Rerun viewer on ``targets`` (``.rrd`` files, URLs), its server bound to 127.0.0.1 only.

    ``port``: the port of the viewer's gRPC server (SDKs stream to it); default Rerun's.
    """
    exe = shutil.which("rerun")
    if exe is None:
        raise RecordingError("the Rerun viewer (`rerun`, from rerun-sdk) is not on PATH")
    extra = [] if port is None else ["--port", str(port)]
    return subprocess.Popen([exe, "--bind", "127.0.0.1", *extra, *map(os.fspath, targets)],
                            start_new_session=True)
