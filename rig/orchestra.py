"""``rig run``'s conductor: the bus, recorder, device and controller processes of one run."""

from __future__ import annotations

import json
import os
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from rig.bus import EMBEDDED
from rig.errors import BusError, RigError
from rig.processes import Child, ChildDied, rig_argv, watch


class Terminated(KeyboardInterrupt):
    """SIGTERM reached ``rig run``: stop as for Ctrl-C."""


def _terminated(signum: int, _frame: object) -> None:
    raise Terminated()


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
    view: bool = False                 # stream live to a Rerun viewer (rig.live)
    view_url: str | None = None        # ... to this one (default: 127.0.0.1:9876, started if absent)
    view_save: Path | None = None      # ... to this .rrd file instead of a viewer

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


def _stats(flags: list[str]) -> dict:
    from rig.bus.embedded.client import stats
    return stats(_flag(flags, "--channel") or os.environ.get("CAN_CHANNEL") or "rig0", timeout=1.0)


@dataclass
class RunOutcome:
    settings: RigSettings
    reports: dict[str, dict] = field(default_factory=dict)
    bus_stats: dict | None = None
    problems: list[str] = field(default_factory=list)
    wall_s: float = 0.0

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

    def _child(self, name: str, argv: list[str], stdin_pipe: bool = False) -> Child:
        child = Child(name, argv, self.tmp / f"{name}.log", stdin_pipe=stdin_pipe)
        self.children.append(child)
        return child.start()

    def _realtime_flags(self) -> list[str]:
        latency = self.s.cpu_latency_us
        return [] if latency is None else ["--cpu-latency", str(latency)]

    def _fault_flags(self) -> list[str]:
        out: list[str] = []
        for f in self.s.faults:
            out += ["--fault", f]
        if self.s.fault_file is not None:
            out += ["--faults", str(self.s.fault_file)]
        return out

    def run(self) -> RunOutcome:
        """Run every part until the duration, a death, Ctrl-C or SIGTERM; always stop them all."""
        if threading.current_thread() is not threading.main_thread():
            return self._run()
        previous = signal.signal(signal.SIGTERM, _terminated)  # `kill PID` stops the parts too
        try:
            return self._run()
        finally:
            signal.signal(signal.SIGTERM, previous)

    def _run(self) -> RunOutcome:
        s = self.s
        outcome = RunOutcome(settings=s)
        t0 = time.monotonic()
        recorder: Child | None = None
        try:
            if s.embedded:
                server = self._child("bus", rig_argv("bus", "serve", *_without(self.bus_flags, "--interface")))
                self._wait_bus(server)
            recorder = self._child("recorder", rig_argv(
                "record", *self.bus_flags, "--out", str(s.path), "--devices", s.device,
                "--report", str(self.tmp / "recorder.json"), "--events-stdin", "--quiet"),
                stdin_pipe=True)
            self._wait_file(recorder, s.path)
            recorder.tell({"kind": "settings", "source": "rig run", "text": "run settings",
                           "detail": {"device": s.device, "controller": s.law, "scenario": s.scenario,
                                      "duration_s": s.duration_s, "seed": s.seed,
                                      "watchdog_ms": s.watchdog_ms, "bus": self.bus_flags,
                                      "faults": list(s.faults)}})
            if s.view or s.view_url or s.view_save:
                self._start_live()
            device = self._child("device", rig_argv(
                "device", s.device, *self.bus_flags, "--scenario", s.scenario, "--seed", str(s.seed),
                "--watchdog-ms", str(s.watchdog_ms), "--report", str(self.tmp / "device.json"),
                "--realtime", s.realtime, *self._realtime_flags(), *self._fault_flags()))
            controller = self._child("controller", rig_argv(
                "control", s.device, *self.bus_flags, "--controller", s.law, "--scenario", s.scenario,
                "--duration", str(s.duration_s), "--report", str(self.tmp / "controller.json"),
                "--realtime", s.realtime, *self._realtime_flags(), *self._fault_flags()))
            recorder.tell({"kind": "start", "source": "rig run",
                           "text": f"device pid {device.pid}, controller pid {controller.pid}"})
            watch(self.children, until=controller, timeout=s.duration_s + 30.0,
                  tick=self._progress(t0))
            device.stop()
        except ChildDied as exc:
            outcome.problems.append(str(exc))
            if recorder is not None:
                recorder.tell({"kind": "fault", "source": "rig run", "text": str(exc).splitlines()[0]})
        except Terminated:
            outcome.problems.append("terminated (SIGTERM): stopped every process")
        except KeyboardInterrupt:
            outcome.problems.append("interrupted (Ctrl-C): stopped every process")
        finally:
            self._finish(outcome, recorder)
        outcome.wall_s = time.monotonic() - t0
        return outcome

    def _start_live(self) -> None:
        """The live viewer node on the run's bus, streaming to a viewer or a file."""
        from rig.live import ensure_viewer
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
            sys.executable, "-m", "rig.live", s.device, *self.bus_flags, *sink,
            "--controller", s.law, "--scenario", s.scenario, "--recording-id", f"{s.path.stem}-live",
            "--ready", str(ready), "--report", str(self.tmp / "live.json")])
        live.expected_exit = True  # a dead viewer must not stop the run; _finish says so
        self._wait_file(live, ready)

    def _stop_live(self, live: Child, outcome: RunOutcome) -> None:
        live.stop(10.0)
        report = _read_json(self.tmp / "live.json")
        if report is not None:
            outcome.reports["live"] = report
        else:
            outcome.problems.append(f"live viewer node wrote no report: {live.why()}\n{live.tail()}")

    def _progress(self, t0: float):
        if not os.isatty(2):
            return None
        from tqdm import tqdm
        bar = tqdm(total=round(self.s.duration_s), unit="s", desc=f"{self.s.device} {self.s.law}",
                   leave=False)

        def tick() -> None:
            bar.n = min(round(time.monotonic() - t0), bar.total)
            bar.refresh()
        return tick

    def _wait_bus(self, server: Child, timeout: float = 10.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                _stats(self.bus_flags)
                return
            except BusError:
                pass
            if not server.alive():
                raise ChildDied(f"bus server (pid {server.pid}) failed: {server.why()}\n{server.tail()}")
            if time.monotonic() > deadline:
                raise ChildDied(f"bus server (pid {server.pid}) not ready after {timeout:.0f} s")
            time.sleep(0.05)

    def _wait_file(self, child: Child, path: Path, timeout: float = 15.0) -> None:
        deadline = time.monotonic() + timeout
        while not path.exists():
            if not child.alive():
                raise ChildDied(f"{child.name} (pid {child.pid}) failed: {child.why()}\n{child.tail()}")
            if time.monotonic() > deadline:
                raise ChildDied(f"{child.name} (pid {child.pid}) did not open {path}")
            time.sleep(0.05)
        time.sleep(0.2)  # let it subscribe before the device boots

    def _finish(self, outcome: RunOutcome, recorder: Child | None) -> None:
        by_name = {c.name: c for c in self.children}
        for name in ("controller", "device"):
            if name in by_name:
                by_name[name].stop()
                report = _read_json(self.tmp / f"{name}.json")
                if report is not None:
                    outcome.reports[name] = report
                elif not outcome.problems:
                    outcome.problems.append(f"{name} wrote no report: {by_name[name].why()}\n"
                                            f"{by_name[name].tail()}")
        time.sleep(0.1)  # frames in flight reach the recorder
        if "live" in by_name:
            self._stop_live(by_name["live"], outcome)
        if self.s.embedded and "bus" in by_name and by_name["bus"].alive():
            try:
                outcome.bus_stats = _stats(self.bus_flags)
            except RigError as exc:
                outcome.problems.append(f"bus statistics unavailable: {exc}")
        if recorder is not None:
            for name, report in outcome.reports.items():
                t0_ns = int(report.get("faults_t0_ns") or 0)
                for t, kind, frame_id, detail in report.get("faults_log") or ():
                    recorder.tell({"kind": "fault", "source": name, "text": f"injected {kind} on 0x{frame_id:03X}",
                                   "detail": {"fault": kind, "frame_id": frame_id, "detail": detail, "t_s": t},
                                   "time_ns": t0_ns + int(t * 1e9)})
                recorder.tell({"kind": "report", "source": name, "text": f"{name} report",
                               "detail": {k: v for k, v in report.items() if k not in ("series", "faults_log")}})
            if outcome.bus_stats is not None:
                recorder.tell({"kind": "report", "source": "bus", "text": "bus statistics",
                               "detail": outcome.bus_stats})
            recorder.tell({"kind": "stop", "source": "rig run", "text": "end of run"})
            recorder.close_stdin()
            if recorder.wait(10.0) is None:
                recorder.stop()
            rec = _read_json(self.tmp / "recorder.json")
            if rec is not None:
                outcome.reports["recorder"] = rec
            else:
                outcome.problems.append(f"recorder wrote no report: {recorder.why()}\n{recorder.tail()}")
        for child in reversed(self.children):
            child.stop()
        if self.s.verbose:
            for child in self.children:
                print(f"--- {child.name} (pid {child.pid}, {child.why()}) ---\n{child.tail(40)}")
