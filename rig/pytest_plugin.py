"""pytest plugin (entry point ``pytest11``): emulated boards for a user's own test suite.

    def test_my_law(emulated_device):
        board = emulated_device("hydraulic", scenario="test2")          # lockstep
        result = board.run(controller=MyLaw(), seconds=2)
        assert_tracking(result, IAPE=5e-3)
        assert_no_fail_safe(result); assert_no_e2e_errors(result)

    @pytest.mark.realtime
    def test_my_program(emulated_device):
        board = emulated_device("hydraulic", realtime=True)             # a board on a bus
        run_my_program(interface=board.interface, channel=board.channel)  # or can.Bus(**board.bus_kwargs)

``emulated_device(name, scenario=None, faults=(), realtime=False, seed=0)``:

- lockstep (``realtime=False``): nothing runs until ``board.run(controller, seconds)``,
  which steps the board and the law in this process (deterministic; :class:`rig.api.Rig`)
  and returns a :class:`rig.api.RunResult`.
- ``realtime=True``: a bus server, a recorder and the board (``rig device``) run as
  processes on a bus of the test's own; ``board.bus_kwargs`` (interface, channel)
  is where to point a controller.  The fixture waits for the board's boot-up
  heartbeat; at the end it stops them and ``board.report()`` gives the board's
  counters.

Every frame of the test is recorded to ``board.recording`` (MCAP, under
``tmp_path``); the file is removed when the test passes and kept (its path in the
report) when it fails.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Sequence

import pytest

if TYPE_CHECKING:  # the plugin loads with every pytest run: the rig itself only when a fixture is used
    from rig.api import RunResult

BOOT_TIMEOUT_S = 15.0  # a process start on a loaded 2-core machine: python imports dominate


def assert_tracking(result: RunResult, **bounds: float) -> None:
    """Each index named (``IAPE=1e-3``, ``RMS_x=0.2``) is present and at most its bound."""
    for name, bound in bounds.items():
        value = result.indices.get(name)
        assert value is not None, f"no index {name} in {sorted(result.indices)}"
        assert value <= bound, f"{name} = {value:.4g} > {bound:.4g} ({result.device}, {result.law}, " \
                               f"{result.scenario})"


def assert_no_fail_safe(result: RunResult) -> None:
    assert not result.fail_safe, f"the board went fail-safe (faults {result.faults})\n{result.summary}"


def assert_no_e2e_errors(result: RunResult) -> None:
    assert result.e2e_errors == 0, f"{result.e2e_errors} E2E errors\n{result.summary}"


def assert_deadline_misses(result: RunResult, at_most: int) -> None:
    assert result.deadline_misses <= at_most, \
        f"{result.deadline_misses} deadline misses > {at_most}\n{result.summary}"


class EmulatedDevice:
    """One emulated board for a test (see the module docstring)."""

    def __init__(self, name: str, workdir: Path, *, scenario: str | None = None,
                 faults: Sequence[str] = (), realtime: bool = False, seed: int = 0) -> None:
        from rig import devices
        self.spec = devices.get(name)
        self.name = self.spec.name
        self.scenario = scenario
        self.faults = tuple(faults)
        self.realtime = realtime
        self.seed = seed
        self.workdir = workdir
        self.recording = workdir / f"{self.name}.mcap"
        self.interface = "hilrig"
        self.channel = f"t{os.getpid()}-{id(self) & 0xFFFF:x}"
        self._children: list[Any] = []
        self.results: list[RunResult] = []
        if realtime:
            self._start()

    @property
    def bus_kwargs(self) -> dict[str, str]:
        """``can.Bus(**board.bus_kwargs)`` reaches the board (real time only)."""
        if not self.realtime:
            from rig.errors import ConfigError
            raise ConfigError("a lockstep board has no bus: call board.run(controller, seconds)")
        return {"interface": self.interface, "channel": self.channel}

    def run(self, controller: Any = None, seconds: float | None = None) -> RunResult:
        """Lockstep: ``controller`` (object, law name or module:Class) against the board."""
        if self.realtime:
            from rig.errors import ConfigError
            raise ConfigError("a real-time board runs until the test ends: point a controller at "
                              "board.bus_kwargs")
        out = self.recording if not self.results else \
            self.recording.with_name(f"{self.name}-{len(self.results)}.mcap")
        from rig.api import Rig
        rig = Rig(self.name, controller, scenario=self.scenario, seed=self.seed, faults=self.faults,
                  out=out)
        result = rig.run(seconds=seconds)
        self.results.append(result)
        return result

    # --- real time ------------------------------------------------------------------------
    def _start(self) -> None:
        from rig.realtime.processes import Child, rig_argv
        from rig.realtime.timeouts import scaled

        bus = ["--interface", self.interface, "--channel", self.channel]
        server = Child("bus", rig_argv("bus", "serve", "--channel", self.channel),
                       self.workdir / "bus.log")
        self._children.append(server.start())
        self._wait_for(lambda: self._bus_up(), server, "the bus server", scaled(BOOT_TIMEOUT_S))
        recorder = Child("recorder", rig_argv("record", *bus, "--out", str(self.recording), "--devices",
                                              self.name, "--quiet"), self.workdir / "recorder.log")
        self._children.append(recorder.start())
        self._wait_for(lambda: self.recording.exists() and self.recording.stat().st_size > 0,
                       recorder, "the recorder", scaled(BOOT_TIMEOUT_S))
        argv = ["device", self.name, *bus, "--seed", str(self.seed),
                "--report", str(self.workdir / "device.json"), "--realtime", "off"]
        if self.scenario is not None:
            argv += ["--scenario", self.scenario]
        for fault in self.faults:
            argv += ["--fault", fault]
        self._listener = self._open_bus()
        device = Child("device", rig_argv(*argv), self.workdir / "device.log")
        self._children.append(device.start())
        self._wait_heartbeat(device, scaled(BOOT_TIMEOUT_S))

    def _open_bus(self):
        from rig.bus import open_bus
        return open_bus(interface=self.interface, channel=self.channel)

    def _bus_up(self) -> bool:
        try:
            self._open_bus().shutdown()
            return True
        except Exception:  # not listening yet
            return False

    def _wait_for(self, ready, child, what: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not ready():
            if not child.alive():
                raise RuntimeError(f"{what} (pid {child.pid}) exited: {child.why()}\n{child.tail()}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"{what} (pid {child.pid}) not ready within {timeout:.0f} s\n{child.tail()}")
            time.sleep(0.05)

    def _wait_heartbeat(self, device, timeout: float) -> None:
        """The board's boot-up heartbeat (0x700 + node) on the bus: it is listening."""
        from rig.protocol import load_protocol
        beat = load_protocol(self.name).heartbeat.frame_id
        deadline = time.monotonic() + timeout
        try:
            while time.monotonic() < deadline:
                msg = self._listener.recv(0.2)
                if msg is not None and msg.arbitration_id == beat:
                    return
                if not device.alive():
                    raise RuntimeError(f"the {self.name} board exited: {device.why()}\n{device.tail()}")
            raise RuntimeError(f"no heartbeat 0x{beat:03X} from the {self.name} board within "
                               f"{timeout:.0f} s\n{device.tail()}")
        finally:
            self._listener.shutdown()

    def report(self) -> dict:
        """The board's end-of-run report (after :meth:`stop`): counters, timing, events."""
        path = self.workdir / "device.json"
        return json.loads(path.read_text()) if path.exists() else {}

    def stop(self) -> None:
        """Stop the board, then the recorder, then the bus (SIGINT each: they write their reports)."""
        while self._children:
            self._children.pop().stop()


@pytest.fixture
def emulated_device(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Any]:
    """``emulated_device(name, scenario=None, faults=(), realtime=False, seed=0)`` -> :class:`EmulatedDevice`."""
    boards: list[EmulatedDevice] = []

    def make(name: str, *, scenario: str | None = None, faults: Sequence[str] = (),
             realtime: bool = False, seed: int = 0) -> EmulatedDevice:
        workdir = tmp_path / f"board{len(boards)}"
        workdir.mkdir()
        board = EmulatedDevice(name, workdir, scenario=scenario, faults=faults, realtime=realtime, seed=seed)
        boards.append(board)
        return board

    yield make
    for board in boards:
        board.stop()
    report = getattr(request.node, "rig_call_report", None)
    failed = report is not None and report.failed
    for board in boards:
        for path in sorted(board.workdir.glob("*.mcap")):
            if failed:
                request.node.add_report_section("teardown", "hilrig", f"recording kept: {path}")
            else:
                path.unlink()


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Any:
    report = yield
    if report.when == "call":
        item.rig_call_report = report  # the fixture's teardown keeps the recording of a failed test
    return report


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "realtime: separate processes on the wall clock")
