"""A recording as a Rerun recording with a layout a control engineer reads at a glance.

One tab per device answers, top to bottom: is it tracking (reference and
measured output, physical units), how large is the error (with the barrier
bounds where the law has them), what the controller does (each input on its
own plot with its saturation limits; Enable, FailSafe, NMT as state lanes),
is the loop healthy (bus load against the budget, tick lateness and round
trip, deadline misses / watchdog / E2E markers).  The events are a text log,
the summary a markdown document; the law's internals have their own tab,
one plot per physical quantity.

Timelines: ``time`` (seconds since the run's start: its first sensor frame,
the loop's first tick; boot frames and setup events come before 0),
``epoch`` (absolute time) and ``tick`` (1 ms ticks since the start).  Runs
compared on one plot start together, so their references line up.  A
recording whose frames carry monotonic timestamps while its events carry
epoch ones is aligned on the first record of each clock.

Entities (``<run>`` is empty for one recording, ``/runs/<label>`` when
comparing): ``<run>/tracking/<device>/...``, ``<run>/inputs/<device>/<signal>``,
``<run>/state/<device>/<signal>``, ``<run>/health/...``,
``<run>/internals/<device>/<key>``, ``<run>/events``, ``<run>/summary``, and
every decoded signal as-is under ``<run>/signals/<device>/<Message>/<Signal>``
(not plotted by default).  Bulk data goes through ``rr.send_columns``.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import re
import shutil
import subprocess
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from controllers.electrostatic import G0, V_MAX
from controllers.gyro import U_MAX
from rig.states import TICK_NS
from rig.errors import RecordingError
from rig.recording.reader import Truncation, frame_to_message, iter_recorded
from rig.recording.topics import EVENTS_TOPIC, RAW_TOPIC, TIMING_TOPIC, split_signal_topic

MonitorSeries = Iterable[tuple[int, str, Mapping[str, float]]]
HIDDEN_SIGNALS = ("CRC", "Counter")  # E2E bookkeeping: logged, not plotted
BUS_LOAD_BUDGET = 0.70  # the bus load a design may plan for, as a fraction
EPOCH_MIN_NS = 10**17  # a timestamp above this (1973) is epoch time, below it monotonic
MIN_WINDOW_NS = 50_000_000  # a shorter statistics window has no meaningful bus load
WINDOW_NS = 500_000_000  # the loop-health windows the view recomputes from the raw frames
_LEVELS = {"fault": "ERROR", "exit": "WARN", "error": "ERROR", "bad-event": "WARN", "skip": "WARN"}
_BUS_FIELDS = ("bus_load", "bus_load_worst", "frames")

# colours: the reference light grey, limits red, runs in this order
REFERENCE_COLOR = (200, 200, 200)
LIMIT_COLOR = (230, 60, 60)
RUN_COLORS = ((255, 150, 30), (40, 190, 255), (200, 90, 255), (120, 220, 90))
SERIES_COLORS = ((255, 150, 30), (40, 190, 255), (120, 220, 90), (200, 90, 255), (255, 220, 60))


@dataclass(frozen=True)
class Quantity:
    """How one value is shown: its legend label (the paper's symbol first), unit, scale to it."""

    label: str
    unit: str
    scale: float = 1.0

    def name(self, run: str = "") -> str:
        return f"{self.label}{f' ({run})' if run else ''} [{self.unit}]"


@dataclass(frozen=True)
class Axis:
    """One tracked output: ``standard_tracking``'s keys with ``suffix``."""

    suffix: str
    title: str
    reference: Quantity
    measured: Quantity
    error: Quantity


@dataclass(frozen=True)
class Input:
    """One control input (a command signal) with its saturation limits in ``quantity.unit``."""

    signal: str
    quantity: Quantity
    limits: tuple[float, float]


@dataclass(frozen=True)
class Display:
    """What a device's tab shows."""

    axes: tuple[Axis, ...]
    inputs: tuple[Input, ...]
    # one plot per group: (title, {monitor key: quantity}); every quantity of a group in one unit
    internals: tuple[tuple[str, Mapping[str, Quantity]], ...]
    # monitor keys shown elsewhere (tracking, inputs) or duplicates
    hidden: frozenset[str] = frozenset()
    states: tuple[str, ...] = ("Enable", "Enabled", "FailSafe", "NmtState", "FaultBits")


UM = 1e6
G0_UM = G0 * UM  # electrostatic: x1 = x / g0, shown as x in um
DISPLAY: dict[str, Display] = {
    "hydraulic": Display(
        axes=(Axis("", "piston position", Quantity("r reference", "mm", 1e3),
                   Quantity("y = x_p measured", "mm", 1e3), Quantity("e = y − r", "µm", UM)),),
        inputs=(Input("SpoolCmd", Quantity("u spool command", "%", 100.0), (-100.0, 100.0)),),
        internals=(
            ("piston velocity", {"v_hat": Quantity("x2 = v̂_p velocity (tracking differentiator)", "mm/s", 1e3),
                                 "alpha": Quantity("α virtual velocity (step 1)", "mm/s", 1e3),
                                 "e2": Quantity("e2 = x2 − α", "mm/s", 1e3)}),
            ("load acceleration", {"PL": Quantity("x3 = (A1 P1 − A2 P2)/m", "m/s²"),
                                   "beta": Quantity("β virtual acceleration (step 2)", "m/s²"),
                                   "e3": Quantity("e3 = x3 − β", "m/s²")}),
            ("spool command before saturation", {"u_raw": Quantity("u unsaturated", "%", 100.0)}),
            ("PI integrator", {"integral": Quantity("∫(r − y) dt", "mm·s", 1e3)}),
        ),
        hidden=frozenset({"r", "e", "e1", "u"})),
    "gyro": Display(
        axes=(Axis("_x", "drive axis x", Quantity("x_d reference", "µm"), Quantity("x measured", "µm"),
                   Quantity("e_x = x − x_d", "µm")),
              Axis("_y", "sense axis y", Quantity("y_d reference", "µm"), Quantity("y measured", "µm"),
                   Quantity("e_y = y − y_d", "µm"))),
        inputs=(Input("ForceX", Quantity("u_x drive-axis force", "1"), (-U_MAX, U_MAX)),
                Input("ForceY", Quantity("u_y sense-axis force", "1"), (-U_MAX, U_MAX))),
        internals=(
            ("observer position estimates", {"xhat": Quantity("x̂", "µm"), "yhat": Quantity("ŷ", "µm")}),
            ("observer velocity estimates", {"vxhat": Quantity("v̂_x", "µm/s"), "vyhat": Quantity("v̂_y", "µm/s")}),
            ("observer innovation (measured − estimate)", {"innov_x": Quantity("x − x̂", "µm"),
                                                          "innov_y": Quantity("y − ŷ", "µm")}),
            ("robust term", {"robust_x": Quantity("robust x", "1"), "robust_y": Quantity("robust y", "1")}),
            ("RBF disturbance estimate", {"fhat_x": Quantity("f̂_x", "1"), "fhat_y": Quantity("f̂_y", "1")}),
            ("RBF adaptive weights", {"w_norm": Quantity("‖Ŵ‖ weight norm", "1")}),
        ),
        hidden=frozenset({"ref_x", "ref_y", "err_x", "err_y", "u_x", "u_y"})),
    "electrostatic": Display(
        axes=(Axis("", "plate position", Quantity("y_d reference", "µm", G0_UM),
                   Quantity("x measured", "µm", G0_UM), Quantity("z1 = x − y_d", "µm", G0_UM)),),
        inputs=(Input("Va", Quantity("V_a top electrode", "V"), (0.0, V_MAX)),
                Input("Vb", Quantity("V_b bottom electrode", "V"), (0.0, V_MAX))),
        internals=(
            ("virtual error", {"z2": Quantity("z2 = x2 − α", "1")}),
            ("normalised input", {"v": Quantity("v", "1")}),
            ("adaptive estimates (full state)", {f"theta{i}": Quantity(f"θ̂{i}", "1") for i in (1, 2, 3)}),
            ("observer velocity estimate", {"x2_hat": Quantity("x̂2", "1")}),
            ("adaptive estimates (output feedback)", {"a1_hat": Quantity("â1", "1"), "a2_hat": Quantity("â2", "1"),
                                                      "beta_hat": Quantity("β̂", "1"),
                                                      "rho_hat": Quantity("ρ̂", "1")}),
        ),
        hidden=frozenset({"yd", "y", "z1", "Va", "Vb"})),
}
OTHER_GROUP = "other values (the law's own units)"
_OTHER_UNIT = "law units"
_TRACK_KEYS = ("reference", "measured", "error")
# markers of the loop's health: key -> legend label
MARKERS = {"deadline_misses": "deadline misses", "watchdog_trips": "watchdog trips",
           "e2e_errors": "E2E errors", "lost_frames": "lost frames", "faults": "EMCY / faults"}
_COUNTERS = {"DeadlineMisses": ("deadline_misses", 65536), "WatchdogTrips": ("watchdog_trips", 256)}
TIMING = {"jitter_p99_us": Quantity("tick lateness p99 (|period − median|)", "µs"),
          "round_trip_p50_us": Quantity("round trip p50", "µs"),
          "round_trip_p99_us": Quantity("round trip p99", "µs")}
BUS = {"bus_load": Quantity("bus load", "%", 100.0), "bus_load_worst": Quantity("bus load, worst case", "%", 100.0)}


def display(device: str) -> Display:
    return DISPLAY.get(device, Display(axes=(), inputs=(), internals=()))


def internal_quantity(device: str, key: str) -> tuple[str, Quantity] | None:
    """``(group, quantity)`` of a monitor key in the internals tab; ``None`` if shown elsewhere."""
    d = display(device)
    if key in d.hidden or any(key == f"{k}{a.suffix}" for a in d.axes for k in _TRACK_KEYS):
        return None
    for group, quantities in d.internals:
        if key in quantities:
            return group, quantities[key]
    return OTHER_GROUP, Quantity(key, _OTHER_UNIT)


def error_bounds(device: str, law: str | None, scenario: str | None) -> dict[str, tuple[float, float]]:
    """Axis suffix -> (lower, upper) bound of the tracking error in the law's units: the barrier.

    Only the board's own laws have one; a user's law (``module:Class``, or one given as an
    object) draws none, and is not made here (its module need not be importable where the
    recording is viewed).
    """
    from rig import registry

    if device != "electrostatic" or (law is not None and law not in registry.laws(device)):
        return {}
    barrier = getattr(registry.make_controller(device, law, scenario).law, "barrier", None)
    return {} if barrier is None else {"": (-math.sqrt(barrier.ka2), math.sqrt(barrier.kb2))}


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

    def column(self, key: str) -> np.ndarray:
        values = self.values[key]
        return np.asarray(values + [np.nan] * (len(self.times) - len(values)), dtype=np.float64)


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


# -- layout ------------------------------------------------------------------------------------

def _paths(run: str, device: str) -> dict[str, str]:
    return {"tracking": f"{run}/tracking/{device}", "inputs": f"{run}/inputs/{device}",
            "state": f"{run}/state/{device}", "health": f"{run}/health/{device}",
            "internals": f"{run}/internals/{device}", "bus": f"{run}/health/bus"}


def _time_axis(time_range: tuple[float, float] | None):
    """The x axis of every plot: the run's span (seconds on ``time``), or automatic (live)."""
    import rerun.blueprint as rrb

    if time_range is None:
        return None
    lo, hi = time_range
    return rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.absolute(seconds=lo),
                                                 end=rrb.TimeRangeBoundary.absolute(seconds=hi)))


def _plot(name: str, entities: Sequence[str], time_range: tuple[float, float] | None = None):
    import rerun.blueprint as rrb

    origin = os.path.commonpath(entities) if entities else "/"
    return rrb.TimeSeriesView(name=name, origin=origin, contents=[f"+ {e}" for e in entities],
                              plot_legend=rrb.PlotLegend(corner="LeftTop", visible=True),
                              axis_x=_time_axis(time_range), tooltips=_TOOLTIPS[0])


_TOOLTIPS = [True]  # off while a screenshot is built: the pointer of Xvfb rests mid-window


def device_views(device: str, runs: Sequence[str] = ("",), *, tracked: bool = True,
                 internals: Iterable[str] = (), sensors: str = "",
                 time_range: tuple[float, float] | None = None) -> dict[str, list]:
    """The views of one device: ``{"main": [...], "internals": [...]}``.

    ``runs``: the run prefixes (``""`` for one run); ``internals``: the monitor
    keys to plot in the internals tab (the groups with none are left out);
    ``sensors``: the sensor message, plotted as-is without a monitor;
    ``time_range``: the x axis (s).
    """
    import rerun.blueprint as rrb

    d = display(device)
    p = [_paths(r, device) for r in runs]
    rows = []
    if tracked:
        rows.append([_plot(f"{a.title}: reference and measured [{a.measured.unit}]",
                           [f"{p[0]['tracking']}/reference{a.suffix}"]
                           + [f"{q['tracking']}/measured{a.suffix}" for q in p], time_range) for a in d.axes])
        bounds = ("bound_lower", "bound_upper") if device == "electrostatic" else ()
        rows.append([_plot(f"{a.title}: tracking error [{a.error.unit}]"
                           + (" with the barrier bounds" if bounds else ""),
                           [f"{q['tracking']}/error{a.suffix}" for q in p]
                           + [f"{p[0]['tracking']}/{b}{a.suffix}" for b in bounds], time_range) for a in d.axes])
    else:
        rows.append([rrb.TimeSeriesView(name=f"{sensors or 'sensors'} as decoded (no controller monitor)",
                                        origin=f"{runs[0]}/signals/{device}/{sensors}",
                                        axis_x=_time_axis(time_range))])
    rows.append([_plot(f"{i.quantity.label} [{i.quantity.unit}] and its limits",
                       [f"{q['inputs']}/{i.signal}" for q in p]
                       + [f"{p[0]['inputs']}/{i.signal}_{b}" for b in ("min", "max")], time_range)
                 for i in d.inputs])
    views = [r[0] if len(r) == 1 else rrb.Horizontal(*r) for r in rows if r]
    shares = [1.0] * len(views) + [1.3]  # the lanes: five rows of state
    views.append(rrb.StateTimelineView(name="enable, fail-safe, NMT state, faults", origin=p[0]["state"],
                                       contents=[f"+ {q['state']}/**" for q in p],
                                       time_view=_time_axis(time_range)))
    health = rrb.Vertical(
        _plot("bus load [%] against the budget", [f"{q['bus']}/{k}" for q in p for k in BUS]
              + [f"{p[0]['bus']}/budget"], time_range),
        _plot("tick lateness and round trip [µs]", [f"{q['health']}/{k}" for q in p for k in TIMING],
              time_range),
        _plot("deadline misses, watchdog trips, E2E errors [count]",
              [f"{q['health']}/markers/{k}{t}" for q in p for k in MARKERS for t in ("", "_total")],
              time_range),
        *[rrb.TextLogView(origin=f"{r}/events", name=f"events{f' ({r})' if r else ''}") for r in runs],
        name="loop health")
    keys = set(internals)
    groups = []
    for group, quantities in (*d.internals, (OTHER_GROUP, {k: None for k in sorted(keys)})):
        present = [k for k in quantities if k in keys
                   and (group != OTHER_GROUP or internal_quantity(device, k)[0] == OTHER_GROUP)]
        if present:
            unit = next(iter(quantities.values())).unit if group != OTHER_GROUP else _OTHER_UNIT
            groups.append(_plot(f"{group} [{unit}]", [f"{q['internals']}/{k}" for q in p for k in present],
                                time_range))
    main = rrb.Horizontal(rrb.Vertical(*views, row_shares=shares, name="signals"), health,
                          column_shares=[3, 2], name=device)
    return {"main": [main], "internals": groups}


def layout(devices: Mapping[str, Mapping[str, Any]], runs: Sequence[str] = ("",), *,
           active: str | None = None, time_range: tuple[float, float] | None = None, tooltips: bool = True):
    """The blueprint: a tab per device, a tab of the law's internals per device, events and summary.

    ``devices``: device -> ``{"tracked": bool, "internals": keys, "sensors": message}`` (see
    :func:`device_views`); ``active``: the tab shown first (default the first device);
    ``time_range``: the x axis of every plot, seconds on ``time`` (``None``: automatic);
    ``tooltips``: hover tooltips on the plots (off for screenshots).
    """
    import rerun.blueprint as rrb

    _TOOLTIPS[0] = tooltips

    tabs = []
    for device, opts in sorted(devices.items()):
        v = device_views(device, runs, tracked=opts.get("tracked", True), internals=opts.get("internals", ()),
                         sensors=opts.get("sensors", ""), time_range=time_range)
        tabs += v["main"]
        if v["internals"]:
            tabs.append(rrb.Grid(*v["internals"], name=f"{device} internals"))
    tabs.append(rrb.Horizontal(
        *[rrb.TextDocumentView(origin=f"{r}/summary", name=f"summary{f' ({r})' if r else ''}") for r in runs],
        rrb.Vertical(*[rrb.TextLogView(origin=f"{r}/events", name=f"events{f' ({r})' if r else ''}")
                       for r in runs]), name="summary and events"))
    # Rerun matches a tab name against views only: a container tab goes by its index
    index = next((i for i, t in enumerate(tabs) if t.name == active), None)
    if active is not None and index is None:
        raise ValueError(f"no tab {active!r}; the tabs are {[t.name for t in tabs]}")
    return rrb.Blueprint(rrb.Tabs(*tabs, active_tab=index),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed", timeline="time"))


def blueprint(roles: Mapping[str, Mapping[str, str]], tracked: Iterable[str] = (),
              internals: Mapping[str, Iterable[str]] | None = None):
    """:func:`layout` for devices named by ``roles`` (device -> role -> message name)."""
    tracked = set(tracked)
    return layout({d: {"tracked": d in tracked,
                       "internals": (internals or {}).get(d, [k for _g, q in display(d).internals for k in q])}
                   for d in roles})


def contents_of(bp) -> list[tuple[str, list[str]]]:
    """``(view name, entity paths it includes)`` of every plot / lane / log view of a blueprint."""
    import rerun.blueprint as rrb

    out: list[tuple[str, list[str]]] = []

    def walk(node) -> None:
        if isinstance(node, rrb.Blueprint):
            for part in node.root_container and [node.root_container] or []:
                walk(part)
        elif isinstance(node, rrb.Container):
            for child in node.contents:
                walk(child)
        elif isinstance(node, rrb.View):
            exprs = node.contents if isinstance(node.contents, list) else [f"+ {node.origin}/**"]
            out.append((node.name, [e[2:].strip() for e in exprs if e.startswith("+")]))
    walk(bp)
    return out


# -- sending -----------------------------------------------------------------------------------

class Scene:
    """Sends one run's rows to a Rerun stream as the layout's entities, on the three timelines.

    Args:
        rec: a ``rerun.RecordingStream``.
        t0: the run's first frame (ns, the frames' clock): ``time`` 0 and ``tick`` 0.
        epoch0: the epoch time (ns) of ``t0``; ``None``: ``t0`` is epoch time if it looks like it.
        run: the entity prefix (``""`` or ``/runs/<label>``); ``label``: its name in legends.
        bounds: :func:`error_bounds` of the run.
    """

    def __init__(self, rec, t0: int, *, epoch0: int | None = None, run: str = "", label: str = "",
                 bounds: Mapping[str, tuple[float, float]] | None = None) -> None:
        self.rec, self.t0, self.run, self.label = rec, t0, run, label
        self.epoch0 = epoch0 if epoch0 is not None else (t0 if t0 >= EPOCH_MIN_NS else None)
        self.bounds = dict(bounds or {})
        self.color = RUN_COLORS[0]
        self._styled: set[str] = set()
        self._state: dict[str, str] = {}
        self._counters: dict[tuple[str, str], float] = {}
        self.rows: dict[str, int] = defaultdict(int)
        self.t_end = t0

    def index(self, times_ns: Sequence[int] | np.ndarray) -> list:
        import rerun as rr

        rel = np.asarray(times_ns, dtype=np.int64) - self.t0
        cols = [rr.TimeColumn("time", duration=rel / 1e9),
                rr.TimeColumn("tick", sequence=np.floor_divide(rel, TICK_NS))]
        if self.epoch0 is not None:
            cols.append(rr.TimeColumn("epoch", timestamp=(rel + self.epoch0).astype("datetime64[ns]")))
        return cols

    def _style(self, entity: str, name: str, color: tuple[int, int, int], *, points: bool = False,
               width: float = 1.5) -> None:
        import rerun as rr

        if entity in self._styled:
            return
        self._styled.add(entity)
        style = (rr.SeriesPoints(names=name, colors=[color], marker_sizes=[4.0]) if points else
                 rr.SeriesLines(names=name, colors=[color], widths=[width]))
        self.rec.log(entity, style, static=True)

    def scalars(self, entity: str, times: Sequence[int] | np.ndarray, values: np.ndarray, name: str,
                color: tuple[int, int, int] | None = None, *, points: bool = False, width: float = 1.5) -> None:
        """One scalar series, its legend ``name`` (with the unit) set once."""
        import rerun as rr

        if len(times) == 0:
            return
        self._style(entity, name, color or self.color, points=points, width=width)
        self.rec.send_columns(entity, indexes=self.index(times),
                              columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)))
        self.rows[entity] += len(times)
        self.t_end = max(self.t_end, int(np.max(times)))

    def states(self, entity: str, times: Sequence[int], labels: Sequence[str]) -> None:
        """A state lane: only the changes are sent."""
        import rerun as rr

        keep_t, keep_s = [], []
        last = self._state.get(entity)
        for t, s in zip(times, labels):
            if s != last:
                keep_t.append(t)
                keep_s.append(s)
                last = s
        self._state[entity] = last
        if keep_t:
            self.rec.send_columns(entity, indexes=self.index(keep_t), columns=rr.StateChange.columns(state=keep_s))
            self.rows[entity] += len(keep_t)

    def send(self, origin: str, series: Series) -> None:
        """``series`` of a raw origin: ``/signals/<device>/<Message>``, ``/tracking/<device>``,
        ``/timing/<device>`` or ``/bus``."""
        if not series.times:
            return
        kind, _, rest = origin.strip("/").partition("/")
        if kind == "signals":
            self._signals(origin, *rest.split("/", 1), series)
        elif kind == "tracking":
            self._tracking(rest, series)
        elif kind == "timing":
            self._timing(rest, series)
        elif kind == "bus":
            self._bus(series)

    def _signals(self, origin: str, device: str, message: str, s: Series) -> None:
        import rerun as rr

        d = display(device)
        for key in s.values:
            self.rec.send_columns(f"{self.run}{origin}/{key}", indexes=self.index(s.times),
                                  columns=rr.Scalars.columns(scalars=s.column(key)))
            self.rows[f"{self.run}{origin}/{key}"] += len(s.times)
        paths = _paths(self.run, device)
        for i in d.inputs:
            if i.signal in s.values:
                self.scalars(f"{paths['inputs']}/{i.signal}", s.times, s.column(i.signal) * i.quantity.scale,
                             i.quantity.name(self.label))
                lo, hi = i.limits
                for b, v in (("min", lo), ("max", hi)):
                    self._limit(f"{paths['inputs']}/{i.signal}_{b}", s.times,
                                v, f"{'lower' if b == 'min' else 'upper'} limit [{i.quantity.unit}]")
        for sig in d.states:
            if sig in s.values:
                self.states(f"{paths['state']}/{sig}", s.times, [_state_label(sig, v) for v in s.column(sig)])
        for sig, (marker, modulus) in _COUNTERS.items():
            if sig in s.values:
                col = s.column(sig)
                prev = self._counters.get((device, sig), col[0])
                steps = np.mod(np.diff(np.concatenate([[prev], col])), modulus)
                self._counters[(device, sig)] = col[-1]
                self._markers(paths, marker, s.times, steps)

    def _limit(self, entity: str, times: Sequence[int], value: float, name: str) -> None:
        """A constant line over ``times``: its first and last point."""
        t = [times[0], times[-1]]
        self.scalars(entity, t, np.array([value, value]), name, LIMIT_COLOR, width=1.0)

    def _tracking(self, device: str, s: Series) -> None:
        d = display(device)
        paths = _paths(self.run, device)
        for a in d.axes:
            for key, q in zip(_TRACK_KEYS, (a.reference, a.measured, a.error)):
                k = f"{key}{a.suffix}"
                if k in s.values:
                    color = REFERENCE_COLOR if key == "reference" else self.color
                    self.scalars(f"{paths['tracking']}/{k}", s.times, s.column(k) * q.scale,
                                 q.name("" if key == "reference" else self.label), color,
                                 width=1.0 if key == "reference" else 2.5)  # the reference on top, thin
            if a.suffix in self.bounds and f"error{a.suffix}" in s.values:
                for b, v in zip(("bound_lower", "bound_upper"), self.bounds[a.suffix]):
                    self._limit(f"{paths['tracking']}/{b}{a.suffix}", s.times, v * a.error.scale,
                                f"barrier {'−k_a' if b == 'bound_lower' else '+k_b'} [{a.error.unit}]")
        n = defaultdict(int)
        for key in s.values:
            found = internal_quantity(device, key)
            if found is None:
                continue
            group, q = found
            color = SERIES_COLORS[n[group] % len(SERIES_COLORS)] if not self.label else self.color
            n[group] += 1
            self.scalars(f"{paths['internals']}/{key}", s.times, s.column(key) * q.scale, q.name(self.label), color)

    def _timing(self, device: str, s: Series) -> None:
        paths = _paths(self.run, device)
        for n, (key, q) in enumerate(TIMING.items()):
            if key in s.values:
                self.scalars(f"{paths['health']}/{key}", s.times, s.column(key), q.name(self.label),
                             SERIES_COLORS[n] if not self.label else self.color)
        for key in ("e2e_errors", "lost_frames"):
            self._markers(paths, key, s.times, s.column(key) if key in s.values else np.zeros(len(s.times)))

    def _markers(self, paths: Mapping[str, str], marker: str, times: Sequence[int], counts: np.ndarray) -> None:
        """A marker where ``counts`` > 0, and the running total as a line (so a quiet run shows 0)."""
        color = SERIES_COLORS[list(MARKERS).index(marker) % len(SERIES_COLORS)]
        hit = np.nonzero(counts > 0)[0]
        self.scalars(f"{paths['health']}/markers/{marker}", np.asarray(times)[hit], counts[hit],
                     f"{MARKERS[marker]}{f' ({self.label})' if self.label else ''} [count]", color, points=True)
        total = self._counters.get((paths["health"], marker), 0.0) + np.cumsum(counts)
        self._counters[(paths["health"], marker)] = float(total[-1])
        self.scalars(f"{paths['health']}/markers/{marker}_total", times, total,
                     f"{MARKERS[marker]} since start{f' ({self.label})' if self.label else ''} [count]", color,
                     width=1.0)

    def _bus(self, s: Series) -> None:
        paths = _paths(self.run, "")
        for n, (key, q) in enumerate(BUS.items()):
            if key in s.values:
                self.scalars(f"{paths['bus']}/{key}", s.times, s.column(key) * q.scale, q.name(self.label),
                             SERIES_COLORS[n] if not self.label else self.color)
        self._limit(f"{paths['bus']}/budget", s.times, BUS_LOAD_BUDGET * 100,
                    f"budget {BUS_LOAD_BUDGET:.0%} [%]")

    def events(self, events: Sequence[tuple[int, str, str]]) -> None:
        """``(time_ns, kind, text)`` rows as a text log; faults also as markers."""
        import rerun as rr

        if not events:
            return
        self.rec.send_columns(f"{self.run}/events", indexes=self.index([t for t, _, _ in events]),
                              columns=rr.TextLog.columns(text=[text for _, _, text in events],
                                                         level=[_LEVELS.get(k, "INFO") for _, k, _ in events]))
        self.rows[f"{self.run}/events"] += len(events)
        faults = [(t, text) for t, k, text in events if k == "fault"]
        for device in {m.group(1) for _t, text in faults if (m := re.match(r"\[(\w+)\]", text))}:
            times = [t for t, text in faults if text.startswith(f"[{device}]")]
            self._markers(_paths(self.run, device), "faults", times, np.ones(len(times)))


def _state_label(signal: str, value: float) -> str:
    from rig.states import NmtState

    v = int(value)
    if signal == "NmtState":
        return f"NMT {NmtState(v).name}" if v in NmtState._value2member_map_ else f"NMT {v}"
    if signal == "FaultBits":
        return "no fault" if v == 0 else f"faults 0x{v:02x}"
    return f"{signal} {'on' if v else 'off'}"


def send_series(rec, origin: str, series: Series, t0: int) -> dict[str, int]:
    """``series`` of a raw origin as the layout's entities (a one-off :class:`Scene`); rows per entity."""
    scene = Scene(rec, t0)
    scene.send(origin, series)
    return dict(scene.rows)


def send_events(rec, events: list[tuple[int, str, str]], t0: int) -> int:
    """``(time_ns, kind, text)`` rows to ``/events`` as a text log; returns the row count."""
    Scene(rec, t0).events(events)
    return len(events)


# -- loading a recording -----------------------------------------------------------------------

@dataclass
class _Loaded:
    series: dict[str, Series] = field(default_factory=lambda: defaultdict(Series))
    roles: dict[str, dict[str, str]] = field(default_factory=lambda: defaultdict(dict))
    events: list[tuple[int, str, str]] = field(default_factory=list)
    run_rows: list[dict] = field(default_factory=list)
    reports: dict[str, dict] = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    t0: int = 0
    epoch0: int | None = None
    t_end: int = 0


class _Clocks:
    """Aligns records of a second clock (epoch vs monotonic) on the first frame."""

    def __init__(self) -> None:
        self.first: dict[bool, int] = {}
        self.frame0: int | None = None  # the first sensor frame: the loop's first tick
        self.any_frame: int | None = None

    def see(self, t: int, frame: bool, start: bool = False) -> None:
        """A record at ``t``; ``frame``: a CAN frame; ``start``: one that may start the run."""
        epoch = t >= EPOCH_MIN_NS
        self.first[epoch] = min(self.first.get(epoch, t), t)
        if frame:
            self.any_frame = t if self.any_frame is None else min(self.any_frame, t)
        if start:
            self.frame0 = t if self.frame0 is None else min(self.frame0, t)

    def to_frames(self, t: int) -> int:
        """``t`` on the frames' clock."""
        frames_epoch = self.frame0 >= EPOCH_MIN_NS
        if (t >= EPOCH_MIN_NS) == frames_epoch:
            return t
        return t - self.first[not frames_epoch] + self.frame0

    def epoch0(self) -> int | None:
        """The epoch time of the first frame (aligned as :meth:`to_frames` does)."""
        return self.frame0 if self.frame0 >= EPOCH_MIN_NS else self.first.get(True)


def _load(mcap_path: str | os.PathLike, monitor: MonitorSeries | None) -> _Loaded:
    out = _Loaded()
    clocks = _Clocks()
    raw: list[tuple[int, str, Any]] = []
    for rec in iter_recorded(mcap_path, truncation=Truncation.STOP):
        t = rec.log_time_ns
        dev_msg = split_signal_topic(rec.topic)
        clocks.see(t, dev_msg is not None, dev_msg is not None and role_of(dev_msg[1]) == "sensors")
        if dev_msg is not None:
            device, message = dev_msg
            out.roles[device][role_of(message)] = message
            raw.append((t, "signal", (device, message, _zeros(rec.decode()))))
        elif rec.topic == EVENTS_TOPIC:
            ev = rec.decode()
            raw.append((ev.time_ns or t, "event", ev))
        elif rec.topic == TIMING_TOPIC:
            raw.append((t, "timing", {f.name: v for f, v in rec.decode().ListFields()}))
        elif rec.topic == RAW_TOPIC:
            clocks.see(t, True)
            raw.append((t, "raw", frame_to_message(rec.decode())))
    if clocks.frame0 is None:
        clocks.frame0 = clocks.any_frame
    if clocks.frame0 is None:
        if not raw:
            raise RecordingError(f"recording {mcap_path} holds no messages")
        clocks.frame0 = min(t for t, _k, _v in raw)
    out.t0, out.epoch0 = clocks.frame0, clocks.epoch0()
    timing = _passive_timing(out.roles) if any(k == "raw" for _t, k, _v in raw) else None
    window_end: int | None = None
    for t_raw, kind, value in raw:
        t = clocks.to_frames(t_raw)
        if kind == "signal":
            out.t_end = max(out.t_end, t)
            device, message, values = value
            out.series[f"/signals/{device}/{message}"].add(t, values)
        elif kind == "event":
            _take_event(out, t, value)
        elif kind == "raw":
            window_end = t + WINDOW_NS if window_end is None else window_end
            if t >= window_end:
                _add_windows(out, timing.window(t), t)
                window_end = t + WINDOW_NS
            m = value
            timing.observe(t, m.arbitration_id, bytes(m.data), dlc=m.dlc, extended=m.is_extended_id,
                           remote=m.is_remote_frame, fd=m.is_fd, brs=m.bitrate_switch)
        elif value.get("scope") == "run":
            out.run_rows.append(value)
        elif timing is None:  # no raw frames: the recorder's own windows
            _add_windows(out, [value], t)
    for t, device, values in monitor or ():
        row = dict(values)
        if "error" not in row and "reference" in row and "measured" in row:
            row["error"] = row["reference"] - row["measured"]
        out.series[f"/tracking/{device}"].add(clocks.to_frames(int(t)), row)
    return out


def _passive_timing(roles: Mapping[str, Mapping[str, str]]):
    """The recorder's loop statistics over the recorded frames, for the devices seen."""
    from rig.protocol import load_protocol
    from rig.recording.node import e2e_checker
    from rig.recording.signals import SignalDecoders
    from rig.recording.timing import PassiveTiming

    decoders = SignalDecoders.for_devices({d: load_protocol(d).node_id for d in roles if d in DISPLAY})
    return PassiveTiming(decoders.ids("sensors"), decoders.ids("command"), e2e_check=e2e_checker(decoders))


def _add_windows(out: _Loaded, rows: Iterable[Mapping[str, Any]], t: int) -> None:
    for row in rows:
        if row.get("window_end_ns", 0) - row.get("window_start_ns", 0) < MIN_WINDOW_NS:
            continue
        origin, numbers = timing_series(row)
        if numbers and (origin != "/bus" or numbers.get("frames")):
            out.series[origin].add(t, numbers)


def _take_event(out: _Loaded, t: int, ev) -> None:
    detail: dict = {}
    if ev.detail_json not in ("", "{}"):
        try:
            detail = json.loads(ev.detail_json)
        except ValueError:
            detail = {"detail": ev.detail_json}
    if ev.kind == "settings":
        out.settings = detail
    elif ev.kind == "report":
        out.reports[ev.source] = detail
    source = f"[{ev.source}] " if ev.source else ""
    short = {k: v for k, v in detail.items() if k != "timestamps" and not isinstance(v, (dict, list))}
    extra = ("  " + ", ".join(f"{k}={v}" for k, v in short.items())) if short and ev.kind != "report" else ""
    out.events.append((t, ev.kind, f"{source}{ev.kind}: {ev.text}{extra}"))


def _fmt(v: float, unit: str = "") -> str:
    return f"{v:,.1f}{f' {unit}' if unit else ''}" if abs(v) >= 100 else f"{v:.3g}{f' {unit}' if unit else ''}"


def summary_markdown(loaded: _Loaded) -> str:
    """The run's summary: settings, duration, tracking, loop timing, bus load, counters."""
    s = loaded.settings
    title = " · ".join(str(s[k]) for k in ("device", "controller", "scenario") if s.get(k)) or "recording"
    lines = [f"# {title}", ""]
    dur = (loaded.t_end - loaded.t0) / 1e9
    start = "" if loaded.epoch0 is None else (
        dt.datetime.fromtimestamp(loaded.epoch0 / 1e9, dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC"))
    lines += [f"- **start** {start or 'unknown (monotonic clock)'}", f"- **duration** {dur:.2f} s"]
    if s:
        lines.append(f"- **seed** {s.get('seed', '?')}, watchdog {s.get('watchdog_ms', '?')} ms, "
                     f"faults {', '.join(map(str, s.get('faults') or [])) or 'none'}")
    for origin, series in loaded.series.items():
        if not origin.startswith("/tracking/"):
            continue
        device = origin.rsplit("/", 1)[-1]
        lines += ["", f"## tracking ({device})", "", "| axis | max abs error | RMS error |", "|---|---|---|"]
        for a in display(device).axes:
            e = series.column(f"error{a.suffix}") * a.error.scale if f"error{a.suffix}" in series.values else None
            e = e[np.isfinite(e)] if e is not None else None
            if e is not None and e.size:
                lines.append(f"| {a.title} | {_fmt(float(np.max(np.abs(e))), a.error.unit)} | "
                             f"{_fmt(float(np.sqrt(np.mean(e * e))), a.error.unit)} |")
    for row in loaded.run_rows:
        if row.get("device"):
            lines += ["", f"## loop timing ({row['device']})", "", "| figure | p50 | p99 | max |", "|---|---|---|---|"]
            for key, name in (("period", "period"), ("round_trip", "round trip")):
                cells = [_fmt(float(row.get(f"{key}_{q}_us", math.nan)), "µs") for q in ("p50", "p99", "max")]
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
            lines.append(f"| lateness (abs period − median) | | {_fmt(float(row.get('jitter_p99_us', math.nan)), 'µs')} | "
                         f"{_fmt(float(row.get('jitter_max_us', math.nan)), 'µs')} |")
            lines.append(f"\nsensor frames {row.get('sensor_frames', 0)}, command frames "
                         f"{row.get('command_frames', 0)}, E2E errors {row.get('e2e_errors', 0)}, "
                         f"lost {row.get('lost_frames', 0)}")
        else:
            lines += ["", "## bus", "", f"- frames {row.get('frames', 0):,}",
                      f"- load mean {100 * float(row.get('bus_load', 0)):.1f} %, worst case "
                      f"{100 * float(row.get('bus_load_worst', 0)):.1f} % (budget {BUS_LOAD_BUDGET:.0%})"]
    counters = (loaded.reports.get("device") or {}).get("counters") or {}
    if counters:
        lines += ["", "## device counters", ""] + [f"- {k.replace('_', ' ')} {v}" for k, v in counters.items()]
    return "\n".join(lines) + "\n"


def run_label(settings: Mapping[str, Any], fallback: str) -> str:
    """A run's name in legends: its law, else ``fallback``."""
    return str(settings.get("controller") or fallback)


def _entity_name(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", label)


def build_rrd(mcap_paths: str | os.PathLike | Sequence[str | os.PathLike], rrd_path: str | os.PathLike, *,
              monitor: MonitorSeries | Sequence[MonitorSeries | None] | None = None,
              active: str | None = None, tooltips: bool = True) -> dict[str, int]:
    """Write ``rrd_path`` from one recording, or several on the same plots, with the layout.

    Args:
        mcap_paths: a recording, or several to compare (aligned on each run's first frame).
        rrd_path: the ``.rrd`` to write.
        monitor: ``(log_time_ns, device, values)`` of the controller's monitor
            (e.g. :func:`rig.sim.replay.monitor_series`), one per recording when several.
        active: the tab shown first (a device, ``<device> internals``, ...).
        tooltips: hover tooltips on the plots (off for a screenshot).

    Returns:
        Rows written per entity path.
    """
    import rerun as rr

    many = not isinstance(mcap_paths, (str, os.PathLike))
    paths = list(mcap_paths) if many else [mcap_paths]
    monitors = list(monitor) if many and monitor is not None else [monitor]
    monitors += [None] * (len(paths) - len(monitors))
    loaded = [_load(p, m) for p, m in zip(paths, monitors)]
    labels: list[str] = []
    for p, ld in zip(paths, loaded):
        label = run_label(ld.settings, Path(p).stem)
        labels.append(label if label not in labels else f"{label}-{len(labels) + 1}")
    runs = [f"/runs/{_entity_name(lb)}" for lb in labels] if many else [""]
    devices: dict[str, dict] = {}
    for ld in loaded:
        for device in ld.roles:
            opts = devices.setdefault(device, {"tracked": False, "internals": set(),
                                               "sensors": ld.roles[device].get("sensors", "")})
            trk = ld.series.get(f"/tracking/{device}")
            if trk is not None:
                opts["tracked"] = True
                opts["internals"] |= {k for k in trk.values if internal_quantity(device, k) is not None}
    name = " vs ".join(labels) if many else Path(paths[0]).stem
    rec = rr.RecordingStream("hilrig", recording_id=name)
    rows: dict[str, int] = {}
    try:
        span = (0.0, max((ld.t_end - ld.t0) / 1e9 for ld in loaded))
        rec.save(os.fspath(rrd_path), default_blueprint=layout(devices, runs, active=active, time_range=span,
                                                                    tooltips=tooltips))
        rec.send_recording_name(name)
        for i, (run, label, ld) in enumerate(zip(runs, labels, loaded)):
            s = ld.settings
            bounds = error_bounds(s["device"], s.get("controller"), s.get("scenario")) if s.get("device") else {}
            scene = Scene(rec, ld.t0, epoch0=ld.epoch0, run=run, label=label if many else "", bounds=bounds)
            scene.color = RUN_COLORS[i % len(RUN_COLORS)]
            for origin, series in ld.series.items():
                scene.send(origin, series)
            scene.events(ld.events)
            rec.log(f"{run}/summary", rr.TextDocument(summary_markdown(ld), media_type=rr.MediaType.MARKDOWN),
                    static=True)
            rec.send_property(f"run{i + 1 if many else ''}".strip(), rr.AnyValues(
                file=os.fspath(paths[i]), duration_s=(ld.t_end - ld.t0) / 1e9,
                **{k: str(v) for k, v in s.items() if k in ("device", "controller", "scenario", "seed")}))
            rows.update(scene.rows)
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
