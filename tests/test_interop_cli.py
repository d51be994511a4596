"""python-can's own command-line tools and cantools against ``-i hilrig`` (issue 15, Build 2).

Each tool runs as a separate process on a private runtime directory, as a user would run it.
Readiness is by signal: a tool has joined the bus when its FIFO appears in the channel's
``.rx`` directory; it has taken every frame sent to it when that FIFO is empty again (FIONREAD
works on the write end of a pipe); a screen shows a frame when tmux's capture-pane has it.
"""

from __future__ import annotations

import datetime
import fcntl
import os
import shutil
import signal
import statistics
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

import can
import pytest

from rig.bus.embedded import direct, lockholder
from rig.bus.embedded.client import EmbeddedBus
from rig.protocol import load_protocol

from conftest import ROOT, wait_for

pytestmark = [pytest.mark.realtime,
              pytest.mark.skipif(not direct.available(), reason="no named pipes here")]

DBC = ROOT / "firmware_sim" / "hydraulic" / "hydraulic.dbc"
SENSORS = load_protocol("hydraulic").sensors  # 0x181 HYD_Sensors: Position, P1, P2


@pytest.fixture
def env(tmp_path, monkeypatch) -> dict[str, str]:
    rt = tmp_path / "rt"
    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(rt))
    return dict(os.environ, HILRIG_RUNTIME_DIR=str(rt), PYTHONPATH=str(ROOT),
                PYTHONUNBUFFERED="1")


def _tools(bus: EmbeddedBus) -> dict[int, Path]:
    """pid -> FIFO of the members of ``bus``'s channel but this process and the counting server.

    By the bus file's slot table: a FIFO that is merely new may be the counting server's, which
    joins when it is ready (late on a loaded machine).
    """
    return {pid: direct.fifo_dir(bus.channel) / f"{tok:016x}"
            for tok, pid, counter in bus._direct.members() if not counter and pid != os.getpid()}


def _joined(bus: EmbeddedBus, proc: subprocess.Popen, what: str) -> Path:
    """The FIFO of the tool ``proc`` on ``bus``'s channel, once it has joined."""
    return wait_for(lambda: _tools(bus).get(proc.pid), f"{what} joining channel {bus.channel!r}",
                    60.0, watch=[proc])


def _pending(fifo: Path) -> int:
    fd = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
    try:
        return struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0" * 4))[0]
    finally:
        os.close(fd)


def _drained(tx: can.BusABC, fifo: Path, proc: subprocess.Popen, what: str) -> None:
    """Wait until ``what`` has taken every frame; then a last one, so the ones before are
    handled too (the tool went back to its recv for it)."""
    wait_for(lambda: _pending(fifo) == 0, f"{what} reading its frames", 30.0, watch=[proc])
    tx.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"end"))
    wait_for(lambda: _pending(fifo) == 0, f"{what} reading the last frame", 30.0, watch=[proc])


def _stop(proc: subprocess.Popen) -> str:
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode in (0, -signal.SIGINT), err
    proc.said = f"exit {proc.returncode}; stdout {out[-800:]!r}; stderr {err[-1500:]!r}"  # type: ignore[attr-defined]
    return out


def _frames() -> list[can.Message]:
    out = [can.Message(arbitration_id=0x100 + k, is_extended_id=False, data=bytes([k] * (k % 9)))
           for k in range(8)]
    out.append(can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=b"\x01\x02"))
    out.append(can.Message(arbitration_id=SENSORS.frame_id, is_extended_id=False,
                           data=SENSORS.encode({"Position": 0.01, "P1": 5e6, "P2": 2e6},
                                               counter=1)))
    return out


def _key(m: can.Message) -> tuple:
    return (m.arbitration_id, m.is_extended_id, bytes(m.data))


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".mcap"])
def test_can_logger_writes_the_frames_with_epoch_timestamps(env, tmp_path, suffix):
    path = tmp_path / f"x{suffix}"
    tx = EmbeddedBus("X", timing="ideal", linger=1.0)  # starts the channel's server
    try:
        proc = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "hilrig", "-c", "X",
                                 "-f", str(path)], env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        fifo = _joined(tx, proc, "can.logger")
        t0 = time.time()
        sent = _frames()
        for m in sent:
            tx.send(m)
        t1 = time.time()
        _drained(tx, fifo, proc, "can.logger")
        _stop(proc)
    finally:
        tx.shutdown()
    reader = can.ASCReader(path, relative_timestamp=False) if suffix == ".asc" \
        else can.LogReader(path)
    with reader:
        got = [m for m in reader if not m.is_error_frame]
    keyed = {_key(m): m for m in got}
    assert {_key(m) for m in sent} <= set(keyed), f"a frame is missing from the log; can.logger: {proc.said}"
    for m in sent:  # epoch seconds: in the window of the sends (ASC keeps ms, BLF 10 us)
        ts = keyed[_key(m)].timestamp
        assert t0 - 1.0 <= ts <= t1 + 1.0, (suffix, ts, t0)
        assert datetime.datetime.fromtimestamp(ts).year == datetime.datetime.now().year
    if suffix == ".asc":
        year = str(datetime.datetime.now().year)
        assert any(line.startswith("date") and year in line
                   for line in path.read_text().splitlines()[:3])
    if suffix == ".log":  # candump -L lines: cantools decodes them with the project's DBC
        out = subprocess.run(["cantools", "decode", str(DBC)], input=path.read_text(), text=True,
                             capture_output=True, timeout=120, env=env)
        assert out.returncode == 0, out.stderr
        assert "HYD_Sensors(" in out.stdout and "Position:" in out.stdout, out.stdout


@pytest.mark.parametrize("suffix", [".log", ".mcap"])
def test_can_player_replays_a_recording_with_its_timing(env, tmp_path, suffix):
    """A recording written through python-can's writers (.mcap: the rig's recorder format)."""
    path, gap, n = tmp_path / f"rec{suffix}", 0.02, 20
    start = time.time() - 60
    frames = [can.Message(timestamp=start + k * gap, arbitration_id=0x200 + k,
                          is_extended_id=False, data=bytes([k, 0xAA])) for k in range(n)]
    with can.Logger(path) as log:
        for m in frames:
            log(m)
    rx = EmbeddedBus("P", timing="ideal", linger=1.0)
    try:
        proc = subprocess.Popen([sys.executable, "-m", "can.player", "-i", "hilrig", "-c", "P",
                                 str(path)], env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        got = []
        deadline = time.monotonic() + 120
        while len(got) < n and time.monotonic() < deadline:
            m = rx.recv(1.0)
            if m is not None:
                got.append(m)
            elif proc.poll() is not None and rx.recv(0) is None:
                break
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
    finally:
        rx.shutdown()
    assert [_key(m) for m in got] == [_key(m) for m in frames]
    # the player sleeps until each frame is due: paced at the recording's gaps. By the median
    # interval: a late frame (the first one's start-up, a stall of the loaded machine) lets the
    # frames due meanwhile go out back to back, which shortened the span by 49 ms in one CI run;
    # the median holds until a stall swallows half the frames
    intervals = [b.timestamp - a.timestamp for a, b in zip(got, got[1:])]
    assert statistics.median(intervals) >= 0.9 * gap, intervals


def test_can_bridge_joins_two_hilrig_channels(env):
    if not (Path(can.__file__).parent / "bridge.py").exists():
        pytest.skip("this python-can has no can.bridge")
    tx = EmbeddedBus("A", timing="ideal", linger=1.0)
    rx = EmbeddedBus("B", timing="ideal", linger=1.0)
    try:
        proc = subprocess.Popen([sys.executable, "-m", "can.bridge",
                                 "--bus1-interface", "hilrig", "--bus1-channel", "A",
                                 "--bus2-interface", "hilrig", "--bus2-channel", "B"],
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        _joined(tx, proc, "can.bridge")
        _joined(rx, proc, "can.bridge")
        sent = _frames()
        for m in sent:
            tx.send(m)
        got = [rx.recv(30) for _ in sent]  # 30 s: two hops of ms even on a loaded machine
        _stop(proc)
    finally:
        tx.shutdown()
        rx.shutdown()
    assert [_key(m) for m in got if m is not None] == [_key(m) for m in sent]


class _Tmux:
    """A tmux server of this test only (its own socket), one window running ``cmd``."""

    def __init__(self, sock: Path, cmd: list[str], env: dict[str, str]) -> None:
        self.base = ["tmux", "-S", str(sock)]
        self.env = env
        shell = " ".join(f"'{c}'" for c in cmd) + "; sleep 600"  # keep the pane to look at
        subprocess.run(self.base + ["new-session", "-d", "-s", "t", "-x", "200", "-y", "50",
                                    shell], env=env, check=True, timeout=60)

    def screen(self) -> str:
        out = subprocess.run(self.base + ["capture-pane", "-p", "-t", "t"], env=self.env,
                             capture_output=True, text=True, timeout=60)
        return out.stdout

    def keys(self, *keys: str) -> None:
        subprocess.run(self.base + ["send-keys", "-t", "t", *keys], env=self.env, check=True,
                       timeout=60)

    def close(self) -> None:
        subprocess.run(self.base + ["kill-server"], env=self.env, timeout=60)


def _under_tmux(env: dict[str, str], tmp_path: Path, cmd: list[str], channel: str,
                frame: can.Message, shows: str) -> str:
    if shutil.which("tmux") is None:
        pytest.skip("no tmux here")
    tx = EmbeddedBus(channel, timing="ideal", linger=1.0)
    tmux = _Tmux(tmp_path / "tmux.sock", cmd, env)
    try:
        wait_for(lambda: _tools(tx), f"{cmd[:3]} joining the bus", 60.0)

        def shown() -> bool:
            tx.send(frame)  # periodic, as a device's: a screen shows what keeps coming
            return shows in tmux.screen()
        wait_for(shown, f"{shows!r} on the screen of {cmd[:3]}", 60.0, poll=0.2)
        screen = tmux.screen()
        tmux.keys("q")
        wait_for(lambda: not _tools(tx), f"{cmd[:3]} quitting on q", 60.0)
        return screen
    finally:
        tmux.close()
        tx.shutdown()


def test_can_viewer_shows_a_received_id(env, tmp_path):
    frame = can.Message(arbitration_id=0x5A5, is_extended_id=False, data=b"\x11\x22\x33")
    screen = _under_tmux(env, tmp_path, [sys.executable, "-m", "can.viewer", "-i", "hilrig",
                                         "-c", "V"], "V", frame, "0x5A5")
    assert "11 22 33" in screen


def test_cantools_monitor_decodes_with_the_project_dbc(env, tmp_path):
    if shutil.which("cantools") is None:
        pytest.skip("no cantools command here")
    frame = can.Message(arbitration_id=SENSORS.frame_id, is_extended_id=False,
                        data=SENSORS.encode({"Position": 0.01, "P1": 5e6, "P2": 2e6}, counter=1))
    screen = _under_tmux(env, tmp_path, ["cantools", "monitor", "-i", "hilrig", "-c", "M",
                                         str(DBC)], "M", frame, "HYD_Sensors")
    assert "Position" in screen


def _state(pid: int) -> str:
    return lockholder.process(pid)[1]


def test_ctrl_z_and_fg_on_can_logger_in_a_shell(env, tmp_path):
    """A user's Ctrl-Z on can.logger in an interactive shell stops that job alone: the other nodes
    go on meanwhile, and after `fg` it prints what came while it was stopped (its FIFO kept it)."""
    if shutil.which("tmux") is None or shutil.which("bash") is None:
        pytest.skip("no tmux or bash here")
    tx = EmbeddedBus("Z", linger=1.0)  # bitrate timing, the default: a receiver syncs under the lock
    rx = EmbeddedBus("Z", linger=1.0)
    tmux = _Tmux(tmp_path / "tmux.sock", ["bash", "--norc", "--noprofile", "-i"], env)
    try:
        tmux.keys(f"{sys.executable} -m can.logger -i hilrig -c Z", "Enter")
        pid = next(iter(wait_for(lambda: _tools(tx), "can.logger joining the bus", 60.0)))

        def shown(ident: int, text: str) -> bool:
            tx.send(can.Message(arbitration_id=ident, is_extended_id=False, data=b"\x01"))
            return text in tmux.screen()
        wait_for(lambda: shown(0x101, " 101 "), "can.logger printing 0x101", 60.0, poll=0.2)
        tmux.keys("C-z")
        wait_for(lambda: "Stopped" in tmux.screen() and _state(pid) in "Tt", "the job stopped", 60.0)
        while rx.recv(0) is not None:  # what came before the stop
            pass
        for k in range(20):  # the bus goes on without it
            tx.send(can.Message(arbitration_id=0x300 + k, is_extended_id=False, data=b"\x02"))
            got = rx.recv(5.0)
            assert got is not None and got.arbitration_id == 0x300 + k
        assert _state(pid) in "Tt"
        tmux.keys("fg", "Enter")
        wait_for(lambda: " 313 " in tmux.screen(), "can.logger printing what came while stopped", 60.0)
        tmux.keys("C-c")
        wait_for(lambda: not _tools(tx), "can.logger leaving the bus on Ctrl-C", 60.0)
    finally:
        tmux.close()
        tx.shutdown()
        rx.shutdown()
