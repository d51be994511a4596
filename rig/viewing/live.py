"""A running rig, live in the Rerun viewer: a passive bus node (never sends).

It sleeps in ``bus.recv(timeout)`` (the timeout is the time to the next
send), decodes the frames of one device with ``rig.protocol`` and streams
them with the entity paths and the layout of :mod:`rig.viewing.view`, on the same two
timelines (``time``: seconds since the first frame; ``log_time``: the bus
timestamp).  To stay cheap on a small machine it batches and decimates:

- each frame ID is kept at most ``rate_hz`` times a second (default 200 Hz;
  the 10 Hz status and heartbeat frames are all kept); the MCAP recording keeps
  the full rate; the E2E bookkeeping signals (``CRC``, ``Counter``), hidden in
  the layout, are left out;
- columns are sent with ``send_columns`` every ``flush_s`` (default 0.1 s).

The reference and the tracking error are not on the bus: with ``law`` given,
the node runs the same controller offline over every sensor frame it sees
(as :func:`rig.sim.replay.through_controller` does; its answers are dropped) and
shows its monitor values under ``/tracking/<device>``.  Bus load and loop
timing come from the recorder's :class:`PassiveTiming` once per ``window_s``;
EMCY frames and NMT state changes go to ``/events``.

Its process: ``python -m rig.cli.live DEVICE [bus flags] (--connect URL | --save FILE.rrd)``.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections import defaultdict
from typing import Any

import can

from rig import registry
from rig.nodes.controller import ControllerNode
from rig.errors import ConfigError, FrameError, RigError
from rig.metrics import standard_tracking
from rig.protocol import load_protocol
from rig.recording.node import e2e_checker
from rig.recording.signals import SignalDecoders
from rig.recording.timing import PassiveTiming
from rig.registry import side_ids
from rig.states import FaultCode, NmtState
from rig.viewing.view import HIDDEN_SIGNALS, Scene, Series, blueprint, error_bounds, open_viewer, role_of, timing_series

DEFAULT_PORT = 9876  # Rerun's default gRPC port
DISPLAY_VARIABLES = ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")  # what the viewer's window needs


def viewer_url(port: int = DEFAULT_PORT) -> str:
    """The URL an SDK streams to, of a viewer on 127.0.0.1."""
    return f"rerun+http://127.0.0.1:{port}/proxy"


def recording_id(stem: str) -> str:
    """A Rerun recording ID for one run's live stream: ``stem`` (the recording's name) and a new suffix.

    A viewer merges every stream of one recording ID into one recording, so two runs
    of one file name (``--out a/run.mcap`` then ``--out b/run.mcap``) would share
    the plots; with its own ID each run is a new recording, which the viewer selects.
    """
    return f"{stem}-live-{uuid.uuid4().hex[:8]}"


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


def listener_pids(port: int) -> set[int | None]:
    """PIDs of the processes listening on TCP ``port`` on loopback or any address (None: not visible)."""
    import psutil

    local = {"127.0.0.1", "0.0.0.0", "::", "::1", "::ffff:127.0.0.1"}
    return {c.pid for c in psutil.net_connections(kind="tcp")
            if c.status == psutil.CONN_LISTEN and c.laddr and c.laddr.port == port and c.laddr.ip in local}


def _describe(pid: int | None) -> str:
    import psutil

    if pid is None:
        return "a process this user cannot see (another user's)"
    try:
        p = psutil.Process(pid)
        return f"pid {pid} ({p.name()}, uid {p.uids().real})"
    except psutil.Error:
        return f"pid {pid}"


def _own_viewer(pid: int | None, started: subprocess.Popen | None) -> bool:
    """Whether ``pid`` is a Rerun viewer of this user (the one just ``started``, or its child)."""
    import psutil

    if pid is None:
        return False
    try:
        p = psutil.Process(pid)
        if started is not None:
            return pid == started.pid or any(a.pid == started.pid for a in p.parents())
        return p.uids().real == os.getuid() and "rerun" in " ".join([p.name(), *p.cmdline()[:2]]).lower()
    except psutil.Error:
        return False


def _check_listener(port: int, started: subprocess.Popen | None) -> None:
    """RigError unless every listener on ``port`` is our Rerun viewer: never stream to a stranger."""
    strangers = [pid for pid in listener_pids(port) if not _own_viewer(pid, started)]
    if strangers:
        raise RigError(f"127.0.0.1:{port} is held by {_describe(strangers[0])}, not a Rerun viewer of "
                       f"yours: refusing to stream the run there; free the port, or use "
                       f"--view-url / --view-save FILE.rrd")


def ensure_viewer(port: int | None = None, timeout: float = 15.0) -> tuple[str, subprocess.Popen | None]:
    """A viewer on 127.0.0.1:``port`` (default :data:`DEFAULT_PORT`): the one there, or a new one.

    Returns its URL and the process started (``None`` if one was running).
    Raises :class:`RigError` if a new one exits or does not listen in time
    (no display, say), or if what listens there is not a Rerun viewer of this
    user (a stranger would receive the run).  A new viewer is left running
    after the run, to look at.
    """
    port = DEFAULT_PORT if port is None else port
    if _listening(port):
        _check_listener(port, None)
        return viewer_url(port), None
    if sys.platform.startswith("linux") and not any(os.environ.get(v) for v in DISPLAY_VARIABLES):
        # up front: without a display the viewer serves its port for a moment, then dies
        raise RigError(f"no display for the Rerun viewer ({', '.join(DISPLAY_VARIABLES)} unset): "
                       f"use --view-save FILE.rrd, or --view-url to stream to a viewer elsewhere")
    proc = open_viewer(port=port)
    deadline = time.monotonic() + timeout
    while not _listening(port):
        if proc.poll() is not None:
            raise RigError(f"the Rerun viewer exited ({proc.returncode}) before listening on "
                           f"127.0.0.1:{port}; no display? use --view-save FILE.rrd")
        if time.monotonic() > deadline:
            raise RigError(f"the Rerun viewer did not listen on 127.0.0.1:{port} within {timeout:.0f} s")
        time.sleep(0.1)
    _check_listener(port, proc)  # someone may have taken the port while it started
    return viewer_url(port), proc



def next_due(due: int, t: int, period_ns: int) -> int:
    """When a frame ID is next kept, after a frame at ``t`` (ns) that was due at ``due``.

    Phase-locked to the first kept frame, so 1 kHz frames give 1/period rows a second
    exactly; after a gap longer than a period, locked to the frame that ended it.
    """
    nxt = due + period_ns
    return nxt if nxt > t else t + period_ns

class LiveView:
    """Decimated columns of one device's frames, sent to a Rerun stream in batches.

    Args:
        rec: a ``rerun.RecordingStream`` already saving or connected.
        device, node_id: whose frames are shown.
        law, scenario: the controller to run offline for ``/tracking`` (``None``: no tracking).
        controller: the law object to run (default: the registry's ``law`` on ``scenario``; e.g.
            one with the run's tuned gains).
        rate_hz: the most rows per second per frame ID.
        window_s: bus-time period of the bus load and loop timing rows.
        bitrate: for the bus load.
    """

    def __init__(self, rec: Any, device: str, *, node_id: int | None = None, law: str | None = None,
                 scenario: str | None = None, rate_hz: float = 200.0, window_s: float = 1.0,
                 bitrate: float = 1_000_000, controller: object | None = None) -> None:
        if not rate_hz > 0 or not window_s > 0:
            raise ConfigError(f"live view: rate_hz and window_s must be > 0, got {rate_hz}, {window_s}")
        self.rec, self.device = rec, device
        self.proto = load_protocol(device, node_id=node_id)
        decoders = SignalDecoders.for_devices({device: self.proto.node_id})
        self.timing = PassiveTiming(decoders.ids("sensors"), decoders.ids("command"), bitrate=bitrate,
                                    e2e_check=e2e_checker(decoders))
        self.node: ControllerNode | None = None
        self._device_ids: set[int] = set()  # what the offline controller takes, as in replay
        if law is not None:
            self._device_ids = side_ids(device, node_id)["device"]
            law, scenario = registry.resolve(device, law, scenario)
            self.node = ControllerNode(device, controller or registry.make_controller(device, law, scenario))
            self.node.enable = False  # it answers nothing anyway: no NMT restarts either
        self._bounds = error_bounds(device, law, scenario) if law is not None else {}
        self._scene: Scene | None = None  # rig.viewing.view's sender, from the first frame on
        self.period_ns = int(1e9 / rate_hz)
        self.window_ns = int(window_s * 1e9)
        self._due: dict[int, int] = {}
        self._series: dict[str, Series] = defaultdict(Series)
        self._events: list[tuple[int, str, str]] = []
        self._nmt: int | None = None
        self._window_end = 0
        self.t0: int | None = None
        self.frames = self.kept = self.decode_errors = 0
        self.rows: dict[str, int] = defaultdict(int)

    def roles(self) -> dict[str, dict[str, str]]:
        """device -> role -> message name, for the layout."""
        return {self.device: {role_of(c.name): c.name for c in self.proto.codecs}}

    def blueprint(self):
        return blueprint(self.roles(), [self.device] if self.node is not None else [])

    def observe(self, msg: can.Message) -> None:
        """Take one frame seen on the bus."""
        t = int(round(msg.timestamp * 1e9))
        if self.t0 is None:
            self.t0, self._window_end = t, t + self.window_ns
        self.frames += 1
        data, fid = bytes(msg.data), msg.arbitration_id
        self.timing.observe(t, fid, data, dlc=msg.dlc, extended=msg.is_extended_id,
                            remote=msg.is_remote_frame, fd=msg.is_fd, brs=msg.bitrate_switch)
        if t >= self._window_end:
            for row in self.timing.window(t):
                origin, numbers = timing_series(row)
                self._series[origin].add(t, numbers)
            self._window_end = t + self.window_ns
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        due = t >= self._due.get(fid, 0)
        if fid in self._device_ids:
            k = self.node.k
            self.node.on_message(msg, now=msg.timestamp)
            if due and fid == self.proto.sensors.frame_id and self.node.k != k:
                values = self.node.controller.monitor()
                self._series[f"/tracking/{self.device}"].add(t, {**values, **standard_tracking(self.device, values)})
        if due:
            self._due[fid] = next_due(self._due.get(fid, t), t, self.period_ns)
            self._decode(t, fid, data)

    def _decode(self, t: int, fid: int, data: bytes) -> None:
        try:
            codec = self.proto.by_id(fid)
            values = codec.decode(data)
        except FrameError:
            self.decode_errors += 1
            return
        self.kept += 1
        self._series[f"/signals/{self.device}/{codec.name}"].add(
            t, {k: v for k, v in values.items() if k not in HIDDEN_SIGNALS})
        if codec is self.proto.emcy and values.get("FaultCode"):
            code = int(values["FaultCode"])
            name = FaultCode(code).name if code in FaultCode._value2member_map_ else str(code)
            self._events.append((t, "fault", f"[{self.device}] EMCY {name}: value "
                                             f"{values.get('FaultValue')}"))
        elif codec is self.proto.heartbeat and values.get("NmtState") != self._nmt:
            self._nmt = int(values["NmtState"])
            name = NmtState(self._nmt).name if self._nmt in NmtState._value2member_map_ else str(self._nmt)
            self._events.append((t, "nmt", f"[{self.device}] NMT state {name}"))

    def flush(self) -> None:
        """Send what accumulated since the last flush."""
        if self.t0 is None:
            return
        if self._scene is None:
            self._scene = Scene(self.rec, self.t0, bounds=self._bounds)
            self.rows = self._scene.rows
        for origin, series in self._series.items():
            self._scene.send(origin, series)
        self._series.clear()
        if self._events:
            self._scene.events(self._events)
            self._events = []

    def report(self) -> dict[str, Any]:
        return {"role": "live", "device": self.device, "frames_seen": self.frames,
                "frames_shown": self.kept, "decode_errors": self.decode_errors,
                "rows": dict(self.rows), "tracking": self.node is not None}


DRAIN_S = 5.0  # at a stop, at most this long on the frames still queued (the conductor allows 10 s)


def stream(bus: can.BusABC, view: LiveView, stop: threading.Event, *, flush_s: float = 0.1,
           on_ready=None) -> None:
    """Feed ``view`` from ``bus`` until ``stop`` is set; send every ``flush_s``."""
    next_flush = time.monotonic() + flush_s
    if on_ready is not None:
        on_ready()
    while not stop.is_set():
        msg = bus.recv(timeout=max(next_flush - time.monotonic(), 0.001))
        if msg is not None:
            view.observe(msg)
        if time.monotonic() >= next_flush:
            view.flush()
            next_flush = time.monotonic() + flush_s
    # the run's nodes have stopped: show what is still queued (a loaded machine leaves a backlog),
    # within a bound so that a stop stays prompt
    deadline = time.monotonic() + DRAIN_S
    while time.monotonic() < deadline and (msg := bus.recv(timeout=0)) is not None:
        view.observe(msg)
    view.flush()
