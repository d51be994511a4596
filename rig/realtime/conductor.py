"""``rig run``'s conductor: the bus, recorder, device and controller processes of one run."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from rig.bus import EMBEDDED
from rig.errors import BusError, ConfigError, RigError
from rig.realtime import host, interrupts
from rig.realtime.cpu import CpuMeter
from rig.realtime.processes import Child, ChildDied, rig_argv, watch
from rig.realtime.timeouts import scaled


SYNC_PRODUCERS = ("node", "controller")
# the recorder's SCHED_FIFO priority: below every loop (59..61), above everything SCHED_OTHER on
# the machine, so a busy host cannot starve it; it sleeps between batches, so it starves nobody
RECORDER_PRIORITY = 10
SETTLE_S = 2.0  # CPU is counted from this long after every process started (imports, start-up)


class Interrupted(RigError):
    """Ctrl-C or SIGTERM reached ``rig run``: stop every part."""


@dataclass(frozen=True)
class BoardSettings:
    """One more board on the run's bus: its device and controller processes."""

    device: str
    law: str
    scenario: str
    gains_file: Path | None = None
    gains: dict[str, float] | None = None
    sensor_faults: tuple[str, ...] = ()  # the --fault flags on this board's signals


@dataclass(frozen=True)
class RigSettings:
    device: str
    law: str
    scenario: str
    duration_s: float
    seed: int
    watchdog_ms: int
    path: Path
    bus_flags: tuple[str, ...]
    realtime: str = "auto"
    cpu_latency_us: int | None = None  # device's and controller's PM QoS request (None: none)
    faults: tuple[str, ...] = ()
    fault_file: Path | None = None
    verbose: bool = False
    view: bool = False                 # stream live to a Rerun viewer (rig.viewing.live)
    view_url: str | None = None        # ... to this one (default: 127.0.0.1:9876, started if absent)
    view_save: Path | None = None      # ... to this .rrd file instead of a viewer
    recover_after: int | None = None   # the controller's ResetFault policy (None: off)
    cycle: str = "device"              # "sync": the board runs on SYNC (0x080)
    sync_producer: str = "controller"        # ... sent by: "node" (rig sync, a process of its own), "controller"
    configure: bool | None = None      # the controller configures the board by SDO (None: in sync)
    gains_file: Path | None = None     # a gains file of ``rig tune``, passed to ``rig control --gains``
    gains: dict[str, float] | None = None  # its gains, for the recording's settings
    more: tuple[BoardSettings, ...] = ()  # further boards on the same bus (rig run A B C)

    def __post_init__(self) -> None:
        if self.sync_producer not in SYNC_PRODUCERS:
            raise ConfigError(f"sync_producer must be one of {', '.join(SYNC_PRODUCERS)}, "
                              f"got {self.sync_producer!r}")

    @property
    def boards(self) -> tuple[BoardSettings, ...]:
        """Every board of the run, the first one's from the single-board fields."""
        first = BoardSettings(self.device, self.law, self.scenario, self.gains_file, self.gains)
        return (first, *self.more)

    @property
    def multi(self) -> bool:
        return bool(self.more)

    def name(self, role: str, board: BoardSettings) -> str:
        """A board's process (and report) name: ``device``, or ``device gyro`` among several."""
        return f"{role} {board.device}" if self.multi else role

    @property
    def sync_node(self) -> bool:
        """Whether the run has a SYNC producer node of its own (``rig sync``)."""
        return self.cycle == "sync" and self.sync_producer == "node"

    @property
    def sdo_configure(self) -> bool:
        return self.cycle == "sync" if self.configure is None else self.configure

    @property
    def embedded(self) -> bool:
        """Whether the bus is the embedded one (flag, else CAN_INTERFACE, else the default)."""
        return (_flag(self.bus_flags, "--interface") or os.environ.get("CAN_INTERFACE")
                or EMBEDDED) == EMBEDDED


def _flag(flags: "list[str] | tuple[str, ...]", name: str) -> str | None:
    flags = list(flags)
    return flags[flags.index(name) + 1] if name in flags else None


def _without(flags: list[str], name: str) -> list[str]:
    if name not in flags:
        return list(flags)
    i = flags.index(name)
    return flags[:i] + flags[i + 2:]


def _stats(flags: list[str], timeout: float = 1.0) -> dict:
    from rig.bus.embedded.client import stats
    return stats(_flag(flags, "--channel") or os.environ.get("CAN_CHANNEL") or "rig0", timeout=timeout)


@dataclass
class RunOutcome:
    settings: RigSettings
    reports: dict[str, dict] = field(default_factory=dict)
    bus_stats: dict | None = None
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # what went wrong on purpose (injected faults)
    wall_s: float = 0.0
    pids: dict[str, int] = field(default_factory=dict)  # process name -> pid
    cpu: dict[str, float] = field(default_factory=dict)  # process name -> % of one core, steady state
    host: list[str] = field(default_factory=list)  # kernel threads that hold a CPU unpreempted (rig.realtime.host)

    @property
    def ok(self) -> bool:
        return not self.problems


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


class Rig:
    """Starts the processes in order, watches them, stops them in reverse order."""

    def __init__(self, settings: RigSettings) -> None:
        self.s = settings
        self.tmp = Path(tempfile.mkdtemp(prefix="hilrig-run-"))
        flags = list(settings.bus_flags)
        if settings.embedded and "--channel" not in flags:
            flags += ["--channel", f"run{os.getpid()}"]  # a bus of this run's own
        self.bus_flags = flags
        self.children: list[Child] = []
        self.signals: list[str] = []  # SIGINT/SIGTERM received, in order

    def _on_signal(self, signum: int, _frame: object) -> None:
        """The first signal asks the run to stop (checked where it waits); each further one escalates.

        Second: SIGTERM to every child's process group; third and later: SIGKILL.
        Never raises, so no cleanup is cut short.
        """
        self.signals.append(signal.Signals(signum).name)
        if len(self.signals) > 1:
            sig = signal.SIGTERM if len(self.signals) == 2 else signal.SIGKILL
            for child in self.children:
                child.expected_exit = True
                child.signal_group(sig)

    def _check_signals(self) -> None:
        if self.signals:
            raise Interrupted(self.signals[0])

    @property
    def hurry(self) -> bool:
        return len(self.signals) > 1

    def _child(self, name: str, argv: list[str], stdin_pipe: bool = False) -> Child:
        child = Child(name, argv, self.tmp / f"{name}.log", stdin_pipe=stdin_pipe)
        self.children.append(child)
        return child.start()

    def _realtime_flags(self) -> list[str]:
        latency = self.s.cpu_latency_us
        return [] if latency is None else ["--cpu-latency", str(latency)]

    def _fault_flags(self, board: BoardSettings | None = None) -> list[str]:
        """The fault flags of a process; among several boards, a sensor fault goes to its board only."""
        from firmware_sim.sensor_faults import is_sensor_fault
        out: list[str] = []
        for f in self.s.faults:
            if self.s.multi and is_sensor_fault(f) and (board is None or f not in board.sensor_faults):
                continue
            out += ["--fault", f]
        if self.s.fault_file is not None:
            out += ["--faults", str(self.s.fault_file)]
        return out

    def run(self) -> RunOutcome:
        """Run every part until the duration, a death, Ctrl-C or SIGTERM; always stop them all.

        The run folder (children's logs, reports) is removed when the run is ok;
        on a failure it is kept and the problems say where.
        """
        if threading.current_thread() is not threading.main_thread():
            outcome = self._run()
        else:
            previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
            self.signals += interrupts.names()  # a Ctrl-C before this whose KeyboardInterrupt was dropped
            try:
                outcome = self._run()
            finally:
                for s, handler in previous.items():
                    signal.signal(s, handler)
        try:
            if self.s.path.stat().st_size == 0:
                self.s.path.unlink()  # a name reserved for a recorder that never wrote
        except OSError:
            pass
        if outcome.ok:
            shutil.rmtree(self.tmp, ignore_errors=True)
        else:
            outcome.problems.append(f"the processes' logs are kept in {self.tmp}")
        return outcome

    def _run(self) -> RunOutcome:
        s = self.s
        outcome = RunOutcome(settings=s, host=host.cpu_holders())
        t0 = time.monotonic()
        recorder: Child | None = None
        try:
            if s.embedded:
                self._refuse_busy_channel()
                server = self._child("bus", rig_argv("bus", "serve", *_without(self.bus_flags, "--interface")))
                self._wait_bus(server)
            recorder = self._child("recorder", rig_argv(
                "record", *self.bus_flags, "--out", str(s.path),
                "--devices", ",".join(b.device for b in s.boards),
                "--report", str(self.tmp / "recorder.json"), "--events-stdin", "--quiet",
                *(["--priority", str(RECORDER_PRIORITY)] if s.realtime != "off" else [])),
                stdin_pipe=True)
            self._wait_file(recorder, s.path, nonempty=True)
            recorder.tell({"kind": "settings", "source": "rig run", "text": "run settings",
                           "detail": {**self._board_detail(),
                                      "duration_s": s.duration_s, "seed": s.seed,
                                      "watchdog_ms": s.watchdog_ms, "bus": self.bus_flags,
                                      "faults": list(s.faults), "cycle": s.cycle,
                                      "sync_producer": s.sync_producer if s.cycle == "sync" else None}})
            if s.view or s.view_url or s.view_save:
                self._start_live()
            if s.sync_node:  # before the device: its first SYNC cycle finds the producer running
                self._child("sync", rig_argv(
                    "sync", *self.bus_flags, "--report", str(self.tmp / "sync.json"), "--quiet",
                    "--realtime", s.realtime, *self._realtime_flags(), *self._fault_flags()))
            devices, controllers = [], []
            for board in s.boards:
                devices.append(self._start_device(board))
                controllers.append(self._start_controller(board))
            sync = next((c for c in self.children if c.name == "sync"), None)
            recorder.tell({"kind": "start", "source": "rig run",
                           "text": ", ".join(f"{c.name} pid {c.pid}" for c in self.children
                                             if c in devices or c in controllers)
                                   + (f", SYNC producer pid {sync.pid}" if sync is not None else "")})
            outcome.pids = {c.name: c.pid for c in self.children}
            progress = self._progress(t0)
            meter = CpuMeter(settle_s=min(SETTLE_S, s.duration_s / 4))

            def tick() -> None:
                self._check_signals()
                meter.sample([(c.name, c.pid) for c in self.children if c.alive()]
                             + [("conductor", os.getpid())])
                if progress is not None:
                    progress()
            self._check_signals()
            # each controller ends at the duration's end
            watch(self.children, until=controllers, timeout=s.duration_s + scaled(30.0), tick=tick)
            outcome.cpu = meter.percent()
            for device in devices:  # after every controller: a board's stop is no other's stall
                device.stop()
        except ChildDied as exc:
            text = self._blame(exc)
            outcome.problems.append(text)
            if recorder is not None:
                recorder.tell({"kind": "fault", "source": "rig run", "text": text.splitlines()[0]})
        except Interrupted as exc:
            outcome.problems.append("terminated (SIGTERM): stopped every process" if str(exc) == "SIGTERM"
                                    else "interrupted (Ctrl-C): stopped every process")
        except KeyboardInterrupt:  # not on the main thread: the caller's Ctrl-C
            outcome.problems.append("interrupted (Ctrl-C): stopped every process")
        finally:
            self._finish(outcome, recorder)
        outcome.wall_s = time.monotonic() - t0
        return outcome

    def _board_detail(self) -> dict:
        """The recording's settings of the boards: one board's at the top, several in a list."""
        rows = [{"device": b.device, "controller": b.law, "scenario": b.scenario, "gains": b.gains}
                for b in self.s.boards]
        return {"boards": rows} if self.s.multi else rows[0]

    def _start_device(self, board: BoardSettings) -> Child:
        s = self.s
        name = s.name("device", board)
        return self._child(name, rig_argv(
            "device", board.device, *self.bus_flags, "--scenario", board.scenario, "--seed", str(s.seed),
            "--watchdog-ms", str(s.watchdog_ms), "--report", str(self.tmp / f"{name}.json"),
            # a configuring master sets the cycle by SDO: the board boots device-clocked
            "--cycle", "device" if s.sdo_configure else s.cycle,
            "--realtime", s.realtime, *self._realtime_flags(), *self._fault_flags(board)))

    def _start_controller(self, board: BoardSettings) -> Child:
        s = self.s
        name = s.name("controller", board)
        return self._child(name, rig_argv(
            "control", board.device, *self.bus_flags, "--controller", board.law, "--scenario", board.scenario,
            "--duration", str(s.duration_s), "--report", str(self.tmp / f"{name}.json"),
            "--realtime", s.realtime, *self._realtime_flags(), *self._fault_flags(),
            *([] if s.recover_after is None else ["--recover-after", str(s.recover_after)]),
            "--cycle", s.cycle,
            *(["--produce-sync" if s.sync_producer == "controller" else "--no-produce-sync"]
              if s.cycle == "sync" else []),
            *([] if board.gains_file is None else ["--gains", str(Path(board.gains_file).resolve())]),
            *(["--configure", "--watchdog-ms", str(s.watchdog_ms)] if s.sdo_configure
              else ["--no-configure"])))

    def _start_live(self) -> None:
        """The live viewer node on the run's bus, streaming to a viewer or a file."""
        from rig.viewing.live import ensure_viewer, recording_id
        s = self.s
        if s.view_save is not None:
            sink = ["--save", str(s.view_save)]
        else:
            try:
                url = s.view_url or ensure_viewer()[0]
            except RigError as exc:
                raise ChildDied(str(exc)) from exc
            sink = ["--connect", url]
        ready = self.tmp / "live.ready"
        live = self._child("live", [
            sys.executable, "-m", "rig.cli.live", s.device, *self.bus_flags, *sink,
            "--controller", s.law, "--scenario", s.scenario, "--recording-id", recording_id(s.path.stem),
            *([] if s.gains_file is None else ["--gains", str(Path(s.gains_file).resolve())]),
            "--ready", str(ready), "--report", str(self.tmp / "live.json")])
        live.expected_exit = True  # a dead viewer must not stop the run; _finish says so
        self._wait_file(live, ready)

    def _stop_live(self, live: Child, outcome: RunOutcome) -> None:
        live.stop(self._grace(10.0))
        report = _read_json(self.tmp / "live.json")
        if report is not None:
            outcome.reports["live"] = report
        else:
            outcome.problems.append(f"live viewer node wrote no report: {live.why()}\n{live.tail()}")

    def _progress(self, t0: float):
        if not os.isatty(2):
            return None
        from tqdm import tqdm
        bar = tqdm(total=round(self.s.duration_s), unit="s", desc=f"{len(self.s.boards)} boards" if self.s.multi else f"{self.s.device} {self.s.law}",
                   leave=False)

        def tick() -> None:
            bar.n = min(round(time.monotonic() - t0), bar.total)
            bar.refresh()
        return tick

    def _channel(self) -> str:
        return _flag(self.bus_flags, "--channel") or os.environ.get("CAN_CHANNEL") or "rig0"

    def _refuse_busy_channel(self) -> None:
        """A channel another run (or anyone) serves is refused before any node of this run joins."""
        from rig.bus.embedded.wire import channel_in_use
        try:
            busy = channel_in_use(self._channel())
        except BusError as exc:  # another user's socket there
            raise ChildDied(f"channel {self._channel()!r} cannot be used: {exc}") from exc
        if busy:
            raise ChildDied(f"channel {self._channel()!r} is in use: a bus server serves it "
                            f"(another run?); choose another --channel or stop that run")

    def _blame(self, exc: ChildDied) -> str:
        """The death to report: the bus server's when it died, as every node then fails."""
        bus = next((c for c in self.children if c.name == "bus"), None)
        if bus is not None and bus.proc is not None and not bus.expected_exit and bus.alive():
            # a node sees a dying server's FIFO close (EPIPE) before the kernel lets its parent
            # reap the server: give that a moment, so the cause is blamed, not the first node
            bus.wait(scaled(1.0))
        if bus is not None and bus.proc is not None and not bus.alive() and not bus.expected_exit:
            return (f"bus server (pid {bus.pid}) died: {bus.why()}; every node lost the bus "
                    f"({str(exc).splitlines()[0]})\n{bus.tail()}")
        return str(exc)

    def _wait_bus(self, server: Child, timeout: float = 10.0) -> None:
        timeout = scaled(timeout)
        deadline = time.monotonic() + timeout
        launched = time.monotonic()
        while True:
            self._check_signals()
            try:
                up = _stats(self.bus_flags).get("uptime_s", 0.0)
                if up > time.monotonic() - launched + 1.0:  # older than our server: someone else's
                    raise ChildDied(f"channel {self._channel()!r} is in use: a bus server started "
                                    f"{up:.0f} s ago serves it; choose another --channel")
                if server.alive():
                    return
            except BusError:
                pass
            if not server.alive():
                raise ChildDied(f"bus server (pid {server.pid}) failed: {server.why()}\n{server.tail()}")
            if time.monotonic() > deadline:
                raise ChildDied(f"bus server (pid {server.pid}) not ready after {timeout:.0f} s")
            time.sleep(0.05)

    def _wait_file(self, child: Child, path: Path, timeout: float = 15.0, nonempty: bool = False) -> None:
        """Wait for ``child`` to create ``path`` (or, ``nonempty``, to write to it: a reserved name)."""
        deadline = time.monotonic() + scaled(timeout)
        while not (path.exists() and (not nonempty or path.stat().st_size > 0)):
            self._check_signals()
            if not child.alive():
                raise ChildDied(f"{child.name} (pid {child.pid}) failed: {child.why()}\n{child.tail()}")
            if time.monotonic() > deadline:
                raise ChildDied(f"{child.name} (pid {child.pid}) did not open {path}")
            time.sleep(0.05)
        time.sleep(0.2)  # let it subscribe before the device boots
        self._check_signals()

    def _finish(self, outcome: RunOutcome, recorder: Child | None) -> None:
        by_name = {c.name: c for c in self.children}
        names = [self.s.name(role, b) for role in ("controller", "device") for b in self.s.boards]
        for name in names + ["sync"]:  # the SYNC last: the board is stopped by then
            if name in by_name:
                by_name[name].stop(self._grace(5.0))
                report = _read_json(self.tmp / f"{name}.json")
                if report is not None:
                    outcome.reports[name] = report
                elif not outcome.problems:
                    outcome.problems.append(f"{name} wrote no report: {by_name[name].why()}\n"
                                            f"{by_name[name].tail()}")
        if not self.hurry:
            time.sleep(scaled(0.1))  # frames in flight reach the recorder (a slow machine: longer)
        if "live" in by_name:
            self._stop_live(by_name["live"], outcome)
        if self.s.embedded and "bus" in by_name and by_name["bus"].alive() and not self.hurry:
            try:
                # the server counts at low priority: on a busy machine it answers late
                outcome.bus_stats = _stats(self.bus_flags, timeout=scaled(5.0))
            except RigError as exc:
                outcome.problems.append(f"bus statistics unavailable: {exc}")
        told = len(outcome.problems)  # a death is on record already
        self._judge(outcome)
        if recorder is not None:
            for name, report in outcome.reports.items():
                t0_ns = int(report.get("faults_t0_ns") or 0)
                for t, kind, frame_id, detail in report.get("faults_log") or ():
                    recorder.tell({"kind": "fault", "source": name, "text": f"injected {kind} on 0x{frame_id:03X}",
                                   "detail": {"fault": kind, "frame_id": frame_id, "detail": detail, "t_s": t},
                                   "time_ns": t0_ns + int(t * 1e9)})
                skipped = (report.get("counters") or {}).get("sensor_skipped")
                if skipped:
                    recorder.tell({"kind": "skip", "source": name,
                                   "text": f"skipped {skipped} stale sensor frames",
                                   "detail": {"skipped": skipped, "device": report.get("device"),
                                              "max_age_us": report.get("max_age_us"),
                                              "timestamps": report.get("skipped_timestamps") or []}})
                recorder.tell({"kind": "report", "source": name, "text": f"{name} report",
                               "detail": {k: v for k, v in report.items()
                                          if k not in ("series", "faults_log", "skipped_timestamps")}})
            if outcome.bus_stats is not None:
                recorder.tell({"kind": "report", "source": "bus", "text": "bus statistics",
                               "detail": outcome.bus_stats})
            for text in outcome.problems[told:]:
                recorder.tell({"kind": "fault", "source": "rig run", "text": text.splitlines()[0]})
            recorder.tell({"kind": "stop", "source": "rig run", "text": "end of run"})
            recorder.close_stdin()
            if recorder.wait(self._grace(10.0)) is None:
                recorder.stop(self._grace(5.0))
            rec = _read_json(self.tmp / "recorder.json")
            if rec is not None:
                outcome.reports["recorder"] = rec
                self._judge_recording(outcome)
            else:
                outcome.problems.append(f"recorder wrote no report: {recorder.why()}\n{recorder.tail()}")
        for child in reversed(self.children):
            child.stop(self._grace(5.0))
        if self.s.verbose:
            for child in self.children:
                print(f"--- {child.name} (pid {child.pid}, {child.why()}) ---\n{child.tail(40)}")

    def _grace(self, seconds: float) -> float:
        """How long a part may take to stop: short once a second signal asked to hurry."""
        return 0.5 if self.hurry else seconds

    @property
    def _injected(self) -> bool:
        return bool(self.s.faults or self.s.fault_file)

    def _flag_problem(self, outcome: RunOutcome, text: str) -> None:
        """A problem, or a note when the run injected faults on purpose."""
        (outcome.notes if self._injected else outcome.problems).append(
            text + (" (faults were injected on purpose)" if self._injected else ""))

    def _judge(self, outcome: RunOutcome) -> None:
        """What the reports say went wrong, so that the exit code tells the truth."""
        for board in self.s.boards:
            self._judge_board(outcome, board)
        foreign = int((outcome.reports.get("sync") or {}).get("foreign_syncs") or 0)
        if foreign:
            self._flag_problem(outcome, f"{foreign} SYNC(s) from another producer on the bus: the "
                                        f"board's cycle stepped on both (one SYNC producer per network)")
        errors = (outcome.bus_stats or {}).get("errors") or {}
        overruns = int(errors.get("rx_overruns") or 0)
        names = {str(c.pid): c.name for c in self.children if c.proc is not None}
        by_pid = dict((outcome.bus_stats or {}).get("rx_overruns_by_pid") or {})
        server = next((str(c.pid) for c in self.children if c.name == "bus"), None)
        if (outcome.bus_stats or {}).get("delivery") == "direct" and by_pid.get(server):
            # node to node the server only counts, at low priority: its overrun loses no node a frame
            missed = int(by_pid.pop(server))
            overruns -= missed
            outcome.notes.append(f"the bus server's count missed {missed} frame(s) (it counts at low "
                                 f"priority: its bus load and per-ID figures are low by that)")
        if overruns:
            who = ", ".join(f"{names.get(pid, 'pid ' + pid)} {n}" for pid, n in by_pid.items())
            self._flag_problem(outcome, f"{overruns} frame(s) lost to receive overruns "
                                        f"({who or 'a node'} did not read its queue in time)")

    def _judge_board(self, outcome: RunOutcome, board: BoardSettings) -> None:
        who = f"{board.device}: " if self.s.multi else ""
        dev = outcome.reports.get(self.s.name("device", board)) or {}
        counters = dev.get("counters") or {}
        final = dev.get("final_state") or {}
        trips = int(counters.get("watchdog_trips") or 0)
        if trips:
            self._flag_problem(outcome, f"{who}the device's command watchdog tripped {trips} time(s) "
                                        f"(no valid command for {self.s.watchdog_ms} ms)")
        if final.get("FailSafe"):
            self._flag_problem(outcome, f"{who}the device ended the run fail-safe (latched; "
                                        "rig control --recover-after N resets it)")
        name = self.s.name("controller", board)
        ctl = outcome.reports.get(name) or {}
        if ctl.get("problem"):  # the controller's own word first: it says more than its exit code
            outcome.problems.insert(0, f"{name}: {ctl['problem']}")

    def _judge_recording(self, outcome: RunOutcome) -> None:
        on_bus = (outcome.bus_stats or {}).get("frames")
        recorded = (outcome.reports.get("recorder") or {}).get("frames_written")
        # more recorded than counted is no loss: a node outside the run (a CANopen master, a
        # logger) still sent after the counters were read, before the recorder stopped
        if on_bus is not None and recorded is not None and on_bus > recorded:
            self._flag_problem(outcome, f"{on_bus - recorded} frame(s) on the bus NOT recorded")
        # on SocketCAN the bus's count is not the rig's to read: the recorder's socket says what it lost
        drops = (outcome.reports.get("recorder") or {}).get("kernel_drops")
        if drops:
            self._flag_problem(outcome, f"the recorder's socket dropped {drops} frame(s): NOT recorded")
