"""Shared fixtures: bus nodes in their own processes; waits by signal with scaled deadlines; markers."""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path
from typing import Callable, Iterable, TypeVar

import pytest

ROOT = Path(__file__).resolve().parents[1]
# the project's packages, as pyproject.toml's import-linter contracts name them
PACKAGES: tuple[str, ...] = tuple(tomllib.loads((ROOT / "pyproject.toml").read_text())
                                  ["tool"]["importlinter"]["root_packages"])
NO_MF4_ENV = "HILRIG_NO_MF4"
# The suite's own processes start without python-can's MF4 support (asammdf: sympy, pandas), as the
# rig's CLI does (rig.lean): ~0.9 s of CPU less per process, and the suite starts hundreds.  The
# MF4 export test runs its processes without it.  This process: kept out while can is imported.
os.environ.setdefault(NO_MF4_ENV, "1")
if "can" not in sys.modules:
    sys.modules.setdefault("asammdf", None)  # type: ignore[arg-type]
    import can  # noqa: E402,F401
if sys.modules.get("asammdf", False) is None:  # here, or by `import rig` in an xdist worker
    del sys.modules["asammdf"]  # importable again: the MF4 export test looks for it
PURE_ENV = "HILRIG_PURE_PYTHON"  # rig.bus.embedded.wire.PURE_ENV
SCALE_ENV = "HILRIG_TEST_TIMEOUT_SCALE"  # multiplies every deadline of a wait (a slow machine: 3)
T = TypeVar("T")

# Modules whose tests run separate processes on the wall clock (bus server, recorder, device,
# controller, ``rig run``); a test elsewhere that does so carries @pytest.mark.realtime itself.
REALTIME_MODULES = {"test_killed_controller", "test_shared_bus", "test_recorder_kill", "test_rig_run",
                    "test_live", "test_bench_smoke"}
# Modules whose every test takes several seconds of CPU (long simulations, many examples).
SLOW_MODULES = {"test_reproduce"}


# ``--dist loadfile`` work units that take the longest, started first in this order (xdist
# otherwise starts the files with the most tests first, and a file of a few long tests, started
# last, runs alone at the end while the other workers idle): the vcan group's QEMU guest (minutes),
# then the most CPU.  A module in SPLIT_BY_PARAM is one unit per parameter of its tests
# (``test_x[p]``): its module fixture, made per parameter, is made on the worker of that parameter only.
FIRST_UNITS = ("test_vcan_guest", "test_reproduce[gyro]", "test_view_layout", "test_campaign_file",
               "test_reproduce[hydraulic]", "test_protocol_codec", "test_reproduce[electrostatic]")
SPLIT_BY_PARAM = {"test_reproduce"}


def _work_unit(nodeid: str) -> str:
    """A test's ``--dist loadfile`` unit: its file, with its parameter in SPLIT_BY_PARAM."""
    path, _, name = nodeid.partition("::")
    if Path(path).stem in SPLIT_BY_PARAM and name.endswith("]"):
        return f"{path}[{name.rsplit('[', 1)[1]}"
    return path


def _unit_rank(unit: str) -> int:
    name = Path(unit).name.replace(".py", "", 1)  # test_x.py[p] -> test_x[p]
    return FIRST_UNITS.index(name) if name in FIRST_UNITS else len(FIRST_UNITS)


def pytest_xdist_make_scheduler(config: pytest.Config, log: object) -> object | None:
    """``--dist loadfile`` by :func:`_work_unit`, FIRST_UNITS first; other modes: xdist's own."""
    if config.getvalue("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class FirstUnitsFirst(LoadFileScheduling):
        ordered = False

        def _split_scope(self, nodeid: str) -> str:
            return _work_unit(nodeid)

        def _assign_work_unit(self, node: object) -> None:
            if not self.ordered:  # the queue is built (by test count) when the first unit goes out
                for unit in sorted(self.workqueue, key=_unit_rank):  # stable: by count otherwise
                    self.workqueue.move_to_end(unit)
                self.ordered = True
            super()._assign_work_unit(node)

    return FirstUnitsFirst(config, log)


def pytest_configure(config: pytest.Config) -> None:
    if not hasattr(config, "workerinput") and sys.dont_write_bytecode:  # once, before any worker
        _compile_the_packages()


def _compile_the_packages() -> None:
    """The rig's bytecode in its packages' ``__pycache__`` (gitignored), before the suite starts
    its processes.

    With bytecode writing off (``PYTHONDONTWRITEBYTECODE``) every process compiles each module it
    imports from source again, and the suite starts several hundred ``rig`` processes: 15-20 % of
    a ``rig run``'s start-up CPU (py-spy; about 0.45 s of CPU a run, docs/testing.md).  What
    Python would have written on a first import, written once here and read by every process.
    """
    import compileall
    for name in PACKAGES:
        compileall.compile_dir(ROOT / name, quiet=2)  # a read-only tree: compiled per process, as before


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: a worker per core and two more.

    The real-time tests spend most of their wall time waiting on the clock (their processes, at
    SCHED_FIFO, run above the workers): with a worker per core and one more the suite kept 1.62 of
    this machine's 2 cores busy (531 s of CPU in 327 s), with two more 1.80 (535 s in 297 s;
    docs/testing.md).
    """
    return len(os.sched_getaffinity(0)) + 2


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        module = item.path.stem
        # the nodes fixture: bus nodes and their server in processes of their own
        if module in REALTIME_MODULES or "nodes" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.realtime)
        if module in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)


def rig_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """``rig ARGS`` in this process (``rig.cli.main.main``, in ``cwd``): its exit status and output as a
    finished process's.  For a command refused before it starts anything: a process of its own
    would spend ~0.3 s of CPU on its imports alone."""
    import contextlib
    import io
    from rig.cli.main import main
    out, err = io.StringIO(), io.StringIO()
    with contextlib.chdir(cwd or os.getcwd()), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as exc:  # argparse's refusal
            code = exc.code if isinstance(exc.code, int) else 1
    return subprocess.CompletedProcess(["rig", *args], code, out.getvalue(), err.getvalue())


def timeout_scale() -> float:
    """``$HILRIG_TEST_TIMEOUT_SCALE`` (default 1): how much longer than here a wait may take."""
    raw = os.environ.get(SCALE_ENV, "1")
    try:
        scale = float(raw)
    except ValueError:
        raise pytest.UsageError(f"{SCALE_ENV}={raw!r} is not a number") from None
    if not scale > 0:
        raise pytest.UsageError(f"{SCALE_ENV}={raw!r} must be > 0")
    return scale


def _exited(proc: object) -> str | None:
    """Why a watched process (``subprocess.Popen`` or ``rig.realtime.processes.Child``) is gone, or None."""
    popen = getattr(proc, "proc", proc)
    code = popen.poll() if popen is not None else None
    if code is None:
        return None
    tail = proc.tail() if hasattr(proc, "tail") else ""
    name = getattr(proc, "name", f"pid {popen.pid}")
    return f"{name} exited with code {code}" + (f":\n{tail}" if tail else "")


def wait_for(predicate: Callable[[], T], what: str, timeout: float,
             watch: Iterable[object] = (), poll: float = 0.05) -> T:
    """Poll ``predicate`` until it returns a true value, and return that value.

    Fails with ``what`` after ``timeout`` x ``$HILRIG_TEST_TIMEOUT_SCALE`` seconds, or at once
    when a process in ``watch`` (``Popen`` or ``Child``) exits: a readiness signal that can no
    longer come.  Bases are generous (several times what this machine takes under load); the
    wait ends as soon as the signal is there, so a generous base costs nothing when all is well.
    """
    limit = timeout * timeout_scale()
    deadline = time.monotonic() + limit
    watched = list(watch)
    while True:
        value = predicate()
        if value:
            return value
        for proc in watched:
            gone = _exited(proc)
            if gone is not None:
                raise AssertionError(f"waiting for {what}: {gone}")
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {limit:.0f} s ({SCALE_ENV}={timeout_scale():g})")
        time.sleep(poll)


def bus_stats(channel: str) -> dict | None:
    """The embedded bus server's statistics of ``channel``, or None while none serves it."""
    from rig.bus.embedded.client import stats
    from rig.errors import BusError
    try:
        return stats(channel, timeout=1.0)
    except BusError:
        return None


def wait_bus(channel: str, server: object, timeout: float = 60.0) -> dict:
    """Wait until a bus server answers on ``channel`` (an ideal-timing server answers in idle
    time, SCHED_IDLE: slowly when every core is busy)."""
    return wait_for(lambda: bus_stats(channel), f"the bus server on channel {channel!r}", timeout,
                    watch=[server])


def wait_frames(channel: str, frame_id: int, count: int, what: str, timeout: float = 30.0,
                watch: Iterable[object] = ()) -> int:
    """Wait until ``count`` frames of ``frame_id`` (standard ID) have crossed ``channel``."""
    key = f"0x{frame_id:03X}"

    def seen() -> int:
        s = bus_stats(channel)
        n = s["per_id"].get(key, 0) if s else 0
        return n if n >= count else 0
    return wait_for(seen, f"{count} {what} frames (0x{frame_id:03X}) on channel {channel!r}", timeout,
                    watch=watch)


@pytest.fixture(scope="session", autouse=True)
def private_runtime_dir(tmp_path_factory: pytest.TempPathFactory) -> Iterable[Path]:
    """Bus servers of this session in a directory of its own, so another session's tests (or rigs)
    on the same default channel never meet them.  An explicit ``$HILRIG_RUNTIME_DIR`` is kept."""
    if os.environ.get("HILRIG_RUNTIME_DIR"):
        yield Path(os.environ["HILRIG_RUNTIME_DIR"])
        return
    path = tmp_path_factory.mktemp("rt")
    os.environ["HILRIG_RUNTIME_DIR"] = str(path)
    try:
        yield path
    finally:
        del os.environ["HILRIG_RUNTIME_DIR"]

@pytest.fixture
def rt(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A private runtime directory for this test's buses: a server another test left lingering on
    the same channel name is never met."""
    run_dir = tmp_path / "rt"
    run_dir.mkdir(mode=0o700)
    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(run_dir))
    return run_dir


# One node: opens the bus, says "ready", then follows commands from stdin
# ("send <json frames>", "periodic <json frame> <period> <count>", "recv <n> <timeout>",
# "quit"), printing every received frame as a JSON line.
NODE = r'''
import json, sys, time
from rig.lean import keep_mf4_out
keep_mf4_out()  # started as the rig's own processes are: ~0.9 s of CPU less per node
import can
from rig.bus.embedded.client import EmbeddedBus

def frame(f):
    ident, ext, rtr, fd, brs, data = f
    return can.Message(arbitration_id=ident, is_extended_id=ext, is_remote_frame=rtr,
                       is_fd=fd, bitrate_switch=brs, data=bytes.fromhex(data),
                       dlc=8 if rtr else None)

bus = EmbeddedBus(**json.loads(sys.argv[1]))
print(json.dumps({"ready": True}), flush=True)
for line in sys.stdin:
    cmd, _, arg = line.strip().partition(" ")
    if cmd == "send":
        for f in json.loads(arg):
            bus.send(frame(f))
    elif cmd == "periodic":
        f, period, count = json.loads(arg)
        msg, t = frame(f), time.monotonic()
        for k in range(count):
            t += period
            time.sleep(max(0.0, t - time.monotonic()))
            bus.send(msg)
    elif cmd == "recv":
        n, timeout = json.loads(arg)
        for _ in range(n):
            m = bus.recv(timeout)
            if m is None:
                break
            print(json.dumps({"rx": [m.arbitration_id, m.is_extended_id, m.is_remote_frame,
                                     m.is_fd, m.bitrate_switch, bytes(m.data).hex(), m.dlc,
                                     m.timestamp, m.sof_timestamp, m.is_rx]}), flush=True)
    elif cmd == "quit":
        break
    print(json.dumps({"done": cmd}), flush=True)
bus.shutdown()
'''


class Node:
    """A bus node in its own process."""

    def __init__(self, script: Path, **bus: object) -> None:
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        self.proc = subprocess.Popen([sys.executable, str(script), json.dumps(bus)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     env=env)
        self.rx: list[list] = []
        # its stdout read by a thread, so that a wait has a deadline even when no line comes
        self._lines: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:  # type: ignore[union-attr]
            self._lines.put(line)
        self._lines.put(None)

    def wait(self, key: str, timeout: float = 60.0) -> None:
        """Take its lines until one holds ``key`` (``ready``, ``done``); received frames go to ``rx``."""
        limit = timeout * timeout_scale()
        deadline = time.monotonic() + limit
        while True:
            try:
                line = self._lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"node pid {self.proc.pid}: no {key!r} line within {limit:.0f} s") from None
            if line is None:
                raise AssertionError(f"node exited early (code {self.proc.wait()}) waiting for {key!r}")
            event = json.loads(line)
            if "rx" in event:
                self.rx.append(event["rx"])
            elif key in event:
                return

    def do(self, cmd: str, arg: object = None, wait: bool = True) -> None:
        self.proc.stdin.write(f"{cmd} {json.dumps(arg)}\n")  # type: ignore[union-attr]
        self.proc.stdin.flush()  # type: ignore[union-attr]
        if wait:
            self.wait("done")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.do("quit", wait=False)
            self.proc.stdin.close()  # type: ignore[union-attr]
            self.proc.wait(20 * timeout_scale())  # its stdout is drained by the reader thread


@pytest.fixture(params=["c", "python"])
def per_frame_path(request, monkeypatch):
    """The embedded bus's per-frame path: its C module, or the Python one it falls back to.

    Set in the environment, so the nodes' processes and their server take it too.
    """
    if request.param == "c":
        pytest.importorskip("rig.bus.embedded._fast",
                            reason="the C per-frame path is not built (no compiler at install)")
        monkeypatch.delenv(PURE_ENV, raising=False)
    else:
        monkeypatch.setenv(PURE_ENV, "1")
    return request.param


@pytest.fixture
def nodes(tmp_path, monkeypatch):
    run_dir = tmp_path / "rt"
    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(run_dir))
    script = tmp_path / "node.py"
    script.write_text(NODE)
    started: list[Node] = []

    def start(**bus: object) -> Node:
        bus.setdefault("linger", 0.3)
        node = Node(script, **bus)
        started.append(node)
        return node

    def ready(*ns: Node) -> None:
        for n in ns:
            n.wait("ready")

    start.ready = ready  # type: ignore[attr-defined]
    yield start
    for n in started:
        n.close()
    sock = run_dir / "t.sock"
    # the server lingers 0.3 s after its last node, then removes its socket
    wait_for(lambda: not sock.exists(), "the auto-started server's exit after its last node", 10.0)


def std(ident: int, data: bytes = b"\x00" * 8) -> list:
    return [ident, False, False, False, False, data.hex()]


@pytest.fixture(autouse=True)
def _device_paths_do_not_leak(monkeypatch):
    """A device loaded by path is named in HILRIG_DEVICES for child processes: only for this test."""
    from rig.devices import ENV
    monkeypatch.setenv(ENV, os.environ.get(ENV, ""))
