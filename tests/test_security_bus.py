"""The embedded bus against a hostile local user and against faults (issue 13, bus side).

- the runtime directory and every file in it: a directory, links or a socket another user
  planted are refused or never followed; sockets and FIFOs 0600; nothing left behind;
- a malformed HELLO costs only its connection;
- a node that never reads is its own overrun, counted per node, and delays no one;
- ``wire.channel_in_use`` tells a run that a channel has a live server;
- kill -9 of the server: nodes get an error naming it, the next start replaces its socket.

The tests of another user's attack need root (to become that user, uid 65534, in a forked
child); elsewhere they are skipped with the reason.
"""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from rig.bus.embedded import direct, wire
from rig.bus.embedded.client import EmbeddedBus, stats
from rig.errors import BusError

ROOT = Path(__file__).resolve().parents[1]
NOBODY = 65534
needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="becoming another user (uid 65534) "
                                "to plant the attack needs root; not root here")


def _wait_for(cond, what: str, limit: float = 20.0) -> None:
    """Poll ``cond`` until true; the limit covers a loaded machine's process start-up."""
    deadline = time.monotonic() + limit
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def _serve(channel: str, timing: str = "ideal") -> subprocess.Popen:
    """A foreground server of ``channel`` (its pid is ours to kill), once it listens."""
    proc = subprocess.Popen([sys.executable, "-m", "rig.bus.embedded.server", "--channel",
                             channel, "--timing", timing, "--auto", "--linger", "0.3"],
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    _wait_for(lambda: proc.poll() is not None or wire.channel_in_use(channel), "the server")
    assert proc.poll() is None, "the server exited at start"
    return proc


def _msg(k: int, aid: int = 0x123) -> can.Message:
    return can.Message(arbitration_id=aid, is_extended_id=False, data=k.to_bytes(8, "little"))


# -- another user as the attacker ---------------------------------------------------
class Attacker:
    """A forked child that drops to uid 65534 in ``cwd`` and runs ``plant`` there.

    ``plant`` may return a listening socket: the child then reports every connection to
    it and every byte it received, until the test says stop.
    """

    def __init__(self, cwd: Path, plant) -> None:
        self._r, w = os.pipe()
        self._stop_r, self._stop_w = os.pipe()
        self.pid = os.fork()
        if self.pid == 0:  # the child: no pytest, no exceptions out of here
            code = 1
            try:
                os.close(self._r)
                os.chdir(cwd)  # as root: the test's tmp_path above is closed to others
                os.setgroups([])
                os.setgid(NOBODY)
                os.setuid(NOBODY)
                listener = plant()
                os.write(w, b"ready\n")
                joined, got = 0, 0
                conns: list[socket.socket] = []
                while listener is not None:
                    ready = select.select([self._stop_r, listener, *conns], [], [], 60)[0]
                    if not ready or self._stop_r in ready:
                        break
                    for s in ready:
                        if s is listener:
                            conns.append(listener.accept()[0])
                            joined += 1
                        else:
                            data = s.recv(4096)
                            got += len(data)
                            if not data:
                                conns.remove(s)
                os.write(w, json.dumps({"joined": joined, "bytes": got}).encode() + b"\n")
                code = 0
            except BaseException as exc:  # reported to the test through the pipe
                os.write(w, f"error {exc!r}\n".encode())
            os._exit(code)
        os.close(w)
        self._lines = os.fdopen(self._r)
        line = self._lines.readline()
        assert line == "ready\n", f"the attacker could not plant: {line!r}"

    def finish(self) -> dict:
        os.write(self._stop_w, b"x")
        report = json.loads(self._lines.readline())
        os.waitpid(self.pid, 0)
        self._lines.close()
        os.close(self._stop_r)
        os.close(self._stop_w)
        return report


def _listen(path: str) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(path)
    os.chmod(path, 0o777)
    s.listen(8)
    return s


def _victims(tmp_path: Path) -> tuple[Path, Path, Path]:
    """A file to overwrite, a folder to empty, a path to create: the attack's targets."""
    precious = tmp_path / "precious.txt"
    precious.write_text("keep me")
    folder = tmp_path / "folder"
    folder.mkdir()
    for name in ("a", "b"):
        (folder / name).write_text(name)
    return precious, folder, tmp_path / "created"


def _untouched(precious: Path, folder: Path, created: Path) -> None:
    assert precious.read_text() == "keep me"
    assert sorted(p.name for p in folder.iterdir()) == ["a", "b"]
    assert not created.exists()


@needs_root
@pytest.mark.parametrize("victim", ["node", "server"])
def test_a_runtime_dir_planted_by_another_user_is_refused(tmp_path, victim):
    """Finding 1: nobody makes <tmp>/hilrig-0 first (0777, links, a fake rig0.sock)."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    os.chmod(tmp, 0o1777)  # like /tmp: everyone may create, sticky
    precious, folder, created = _victims(tmp_path)

    def plant():
        d = "hilrig-0"  # root's name, made by nobody
        os.mkdir(d, 0o777)
        os.chmod(d, 0o777)
        os.symlink(precious, f"{d}/rig0.bus.tmp")
        os.symlink(precious, f"{d}/rig0.bus")
        os.symlink(folder, f"{d}/rig0.rx")
        os.symlink(created, f"{d}/rig0.lock")
        os.symlink(created, f"{d}/rig0.log")
        return _listen(f"{d}/rig0.sock")

    attacker = Attacker(tmp, plant)
    env = {k: v for k, v in os.environ.items()
           if k not in ("HILRIG_RUNTIME_DIR", "XDG_RUNTIME_DIR")}
    env.update(TMPDIR=str(tmp), PYTHONPATH=str(ROOT))
    code = ("from rig.bus.embedded.client import EmbeddedBus\n"
            "EmbeddedBus('rig0', timing='ideal', connect_timeout=10).shutdown()"
            if victim == "node" else
            "from rig.bus.embedded.server import main\nraise SystemExit(main(['--channel', "
            "'rig0', '--timing', 'ideal']))")
    try:
        done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                              text=True, timeout=60)
    finally:
        report = attacker.finish()
    assert done.returncode != 0
    assert "belongs to uid 65534" in done.stderr and "refusing" in done.stderr, done.stderr
    _untouched(precious, folder, created)
    assert report == {"joined": 0, "bytes": 0}  # root's node never reached the fake bus

    # the same, once the planted folder is gone: root makes its own, private
    subprocess.run(["rm", "-rf", str(tmp / "hilrig-0")], check=True)
    code = ("from rig.bus.embedded.client import EmbeddedBus\n"
            "b = EmbeddedBus('rig0', timing='ideal', connect_timeout=10, linger=0.2)\n"
            "import os, stat\n"
            "print(oct(stat.S_IMODE(os.lstat(os.environ['TMPDIR'] + '/hilrig-0').st_mode)))\n"
            "b.shutdown()")
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["0o700"]
    st = os.lstat(tmp / "hilrig-0")
    assert st.st_uid == 0 and stat.S_IMODE(st.st_mode) == 0o700


@pytest.mark.parametrize("mode,owner", [(0o755, "self"), (0o700, "link")])
def test_a_runtime_dir_that_is_not_private_is_refused(tmp_path, monkeypatch, mode, owner):
    """Open to others, or a link: refused with what is wrong and what to do."""
    monkeypatch.delenv("HILRIG_RUNTIME_DIR", raising=False)
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path))
    uid = os.getuid()
    real = tmp_path / "elsewhere"
    real.mkdir(mode=mode)
    os.chmod(real, mode)
    if owner == "link":
        (tmp_path / f"hilrig-{uid}").symlink_to(real)
    else:
        real.rename(tmp_path / f"hilrig-{uid}")
    with pytest.raises(BusError, match="refusing" if owner == "self" else "symbolic link") as err:
        wire.runtime_dir()
    assert "HILRIG_RUNTIME_DIR" in str(err.value)


def test_links_in_the_runtime_dir_are_never_followed(rt, tmp_path):
    """Links where the bus makes its table, FIFO folder, lock and log: replaced or refused,
    never followed."""
    precious, folder, created = _victims(tmp_path)
    (rt / "t.bus.tmp").symlink_to(precious)
    (rt / "t.bus").symlink_to(precious)
    (rt / "t.rx").symlink_to(folder)
    bus = EmbeddedBus("t", timing="ideal", linger=0.2)
    other = EmbeddedBus("t", timing="ideal", linger=0.2)
    try:
        bus.send(_msg(1))
        assert other.recv(10).data == bytearray(_msg(1).data)
        assert not (rt / "t.rx").is_symlink() and not (rt / "t.bus").is_symlink()
    finally:
        bus.shutdown()
        other.shutdown()
    _untouched(precious, folder, created)
    for name in ("u.lock", "u.log"):
        link = rt / name
        link.symlink_to(created)
        with pytest.raises(BusError, match=name.replace(".", r"\.")):
            EmbeddedBus("u", timing="ideal", linger=0.2)
        link.unlink()
    _untouched(precious, folder, created)


@needs_root
def test_a_socket_of_another_user_is_never_joined(rt, tmp_path):
    """A fake rig0.sock: its file owned by nobody, or (chowned to us) its server run by nobody."""
    home = tmp_path / "nobody"
    home.mkdir()
    os.chown(home, NOBODY, NOBODY)
    attacker = Attacker(home, lambda: _listen("fake.sock"))
    try:
        (home / "fake.sock").rename(rt / "t.sock")
        with pytest.raises(BusError, match="belongs to uid 65534"):
            EmbeddedBus("t", timing="ideal")
        with pytest.raises(BusError, match="belongs to uid 65534"):
            wire.channel_in_use("t")  # a run asking must not take it for free either
        os.lchown(rt / "t.sock", 0, 0)  # the file passes; the server at its end does not
        with pytest.raises(BusError, match="runs as uid 65534"):
            EmbeddedBus("t", timing="ideal")
    finally:
        report = attacker.finish()
    assert report["bytes"] == 0  # not one byte of a HELLO reached the fake server


def test_files_are_private_whatever_the_umask(rt):
    """Socket and FIFOs 0600, FIFO folder 0700, with umask 0 in the node and its server."""
    old = os.umask(0)
    try:
        bus = EmbeddedBus("t", timing="ideal", linger=0.2)
    finally:
        os.umask(old)
    try:
        modes = {p.name: stat.S_IMODE(os.lstat(p).st_mode) for p in rt.iterdir()}
        fifos = {p.name: stat.S_IMODE(os.lstat(p).st_mode) for p in (rt / "t.rx").iterdir()}
    finally:
        bus.shutdown()
    assert modes["t.sock"] == 0o600 and modes["t.bus"] == 0o600 and modes["t.rx"] == 0o700
    assert modes["t.lock"] == 0o600
    assert len(fifos) == 2 and set(fifos.values()) == {0o600}  # the node's and the server's


@pytest.mark.parametrize("timing", ["ideal", "bitrate"])
def test_nothing_is_left_behind(rt, timing):
    """Finding 10: lock, socket, table, FIFOs, empty log: gone once the server exits."""
    buses = [EmbeddedBus("t", timing=timing, linger=0.2) for _ in range(2)]
    buses[0].send(_msg(1))
    assert buses[1].recv(10) is not None
    for bus in buses:
        bus.shutdown()
    _wait_for(lambda: not any(rt.iterdir()), f"an empty runtime dir (left: {list(rt.iterdir())})")


# -- the server against malformed records ------------------------------------------
def _raw(channel: str) -> socket.socket:
    sock = wire.connect(channel, 5.0)
    return sock


def _hello(flags: int = 0, dlc: int = 0, length: int = 0, bitrate: int = 0,
           data_bitrate: float = 0.0, version: float = float(wire.VERSION)) -> bytes:
    return wire.HEADER.pack(wire.HELLO, flags, dlc, length, bitrate, data_bitrate, version)


BAD_HELLOS = {
    "nan data bitrate": _hello(data_bitrate=float("nan")),
    "inf data bitrate": _hello(data_bitrate=float("inf")),
    "-inf data bitrate": _hello(data_bitrate=float("-inf")),
    "negative data bitrate": _hello(data_bitrate=-1e6),
    "fractional data bitrate": _hello(data_bitrate=500_000.5),
    "huge data bitrate": _hello(data_bitrate=1e300),
    "huge bitrate": _hello(bitrate=0xFFFFFFFF),
    "nan version": _hello(version=float("nan")),
    "unknown flags": _hello(flags=0xFF),
    "a payload": _hello(length=3) + b"abc",
    "huge length": _hello(length=0xFFFF) + bytes(100),
    "truncated": _hello()[:7],
    "a frame first": wire.HEADER.pack(wire.FRAME, 0, 1, 1, 0x10, 0.0, 0.0) + b"\x01",
    "a join first": wire.HEADER.pack(wire.JOIN, 0, 0, 8, 0, 0.0, 0.0) + bytes(8),
    "an unknown kind": wire.HEADER.pack(200, 0, 0, 0, 0, 0.0, 0.0),
}


@pytest.mark.parametrize("timing", ["ideal", "bitrate"])
def test_a_malformed_hello_costs_only_its_connection(rt, per_frame_path, timing):
    """Finding 2: a HELLO with a NaN data bitrate (and the like) once killed the server."""
    tx = EmbeddedBus("t", timing=timing, linger=0.3)
    rx = EmbeddedBus("t", timing=timing, linger=0.3)
    try:
        pid = wire.server_pid("t")
        for k, (name, record) in enumerate(BAD_HELLOS.items()):
            sock = _raw("t")
            sock.sendall(record)
            if name == "truncated":
                sock.shutdown(socket.SHUT_WR)  # cut mid-record: the server sees the end
            got = b""
            while True:  # the server answers (REFUSE) and closes: it does not hang up on us all
                try:
                    chunk = sock.recv(4096)
                except ConnectionResetError:  # it closed with our bytes unread
                    break
                if not chunk:
                    break
                got += chunk
            sock.close()
            if got:
                assert got[0] == wire.REFUSE, name
            tx.send(_msg(k))
            m = rx.recv(10)
            assert m is not None and m.data == bytearray(_msg(k).data), name
        st = stats("t")
        assert wire.server_pid("t") == pid  # the same server throughout
        assert st["errors"]["protocol_errors"] == len(BAD_HELLOS)
        assert st["nodes"] == 2
    finally:
        tx.shutdown()
        rx.shutdown()


JOINER = r'''
import sys
from rig.bus.embedded import wire
sock = wire.connect("t", 5.0)
sock.sendall(wire.HEADER.pack(wire.HELLO, 0, 0, 0, 0, 0.0, float(wire.VERSION)))
assert wire.HEADER.unpack_from(sock.recv(4096))[0] == wire.WELCOME
sock.sendall(wire.HEADER.pack(wire.JOIN, 0, 0, 8, 0, 0.0, 0.0)
             + int(sys.argv[1]).to_bytes(8, "little"))
print("dropped" if sock.recv(4096) == b"" else "kept")
'''


def test_a_join_with_another_nodes_token_is_refused(rt):
    """A JOIN must name the caller's own slot: else a peer could have another node's freed."""
    victim = EmbeddedBus("t", timing="ideal", linger=0.3)
    tx = EmbeddedBus("t", timing="ideal", linger=0.3)
    try:
        done = subprocess.run([sys.executable, "-c", JOINER, str(victim._direct.token)],
                              capture_output=True, text=True, timeout=60,
                              env=dict(os.environ, PYTHONPATH=str(ROOT)))
        assert done.stdout.split() == ["dropped"], done.stderr
        tx.send(_msg(7))
        assert victim.recv(10) is not None  # still a member
        assert stats("t")["errors"]["protocol_errors"] == 1
    finally:
        victim.shutdown()
        tx.shutdown()


# -- a node that never reads ----------------------------------------------------------
SILENT = r'''
import sys
from rig.bus.embedded.client import EmbeddedBus
bus = EmbeddedBus("t", timing="ideal", linger=0.3)
print("ready", flush=True)
sys.stdin.readline()  # never reads the bus; exits when told
bus.shutdown()
'''


def test_a_node_that_never_reads_is_its_own_overrun(rt, per_frame_path):
    """Finding 4: its full FIFO costs it alone: counted for its pid; the others lose nothing."""
    silent = subprocess.Popen([sys.executable, "-c", SILENT], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True,
                              env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert silent.stdout.readline() == "ready\n"
    tx = EmbeddedBus("t", timing="ideal", linger=0.3)
    rx = EmbeddedBus("t", timing="ideal", linger=0.3)
    n = 2 * direct.PIPE_SIZE // (wire.HEADER.size + 8)  # twice what its FIFO holds
    window = 1000  # the honest reader may lag this far: far less than its FIFO holds
    got: list[int] = []
    progress = threading.Condition()

    def read() -> None:
        while len(got) < n:
            m = rx.recv(10)
            if m is None:
                return
            with progress:
                got.append(int.from_bytes(m.data, "little"))
                progress.notify()

    t = threading.Thread(target=read)
    t.start()
    try:
        for k in range(n):
            if k % window == 0:
                with progress:  # a honest reader that keeps up: paced, not a race
                    assert progress.wait_for(lambda: len(got) >= k - window or
                                             not t.is_alive(), 60), "the reader stalled"
            tx.send(_msg(k))
        t.join(60)
        assert got == list(range(n))  # the honest reader lost nothing, in order
        st = stats("t")
        by_pid = st["rx_overruns_by_pid"]
        lost = by_pid.get(str(silent.pid), 0)
        assert 0 < lost < n, by_pid  # it lost what did not fit in its FIFO
        assert str(os.getpid()) not in by_pid  # tx's and rx's process lost nothing
        assert st["errors"]["rx_overruns"] == sum(by_pid.values())
    finally:
        tx.shutdown()
        rx.shutdown()
        silent.communicate("quit\n", timeout=30)


# -- a run asks whether a channel is taken ------------------------------------------
def test_channel_in_use(rt):
    """Finding 8b: the answer `rig run` needs before any of its nodes joins."""
    assert not wire.channel_in_use("t")
    bus = EmbeddedBus("t", timing="ideal", linger=0.2)
    try:
        assert wire.channel_in_use("t")
        assert not wire.channel_in_use("u")
    finally:
        bus.shutdown()
    _wait_for(lambda: not wire.channel_in_use("t"), "the server's exit")


# -- kill -9 of the server ------------------------------------------------------------
@pytest.mark.parametrize("timing", ["ideal", "bitrate"])
def test_a_killed_server_is_named_and_its_socket_replaced(rt, per_frame_path, timing):
    """Finding 12: nodes say which server is gone; the next start takes over its socket."""
    server = _serve("t", timing)
    node = EmbeddedBus("t", timing=timing, start_server=False)
    try:
        os.kill(server.pid, signal.SIGKILL)
        server.wait(10)
        with pytest.raises(wire.ServerGoneError) as err:
            node.recv(10)
        assert str(err.value) == f"the bus server of channel t (pid {server.pid}) is gone"
        assert isinstance(err.value, BusError)
    finally:
        node.shutdown()
    assert stat.S_ISSOCK(os.lstat(rt / "t.sock").st_mode)  # stale, left by the killed one
    assert not wire.channel_in_use("t")
    a = EmbeddedBus("t", timing=timing, linger=0.2)
    b = EmbeddedBus("t", timing=timing, linger=0.2)
    try:
        assert wire.server_pid("t") not in (None, server.pid)
        a.send(_msg(3))
        assert b.recv(10).data == bytearray(_msg(3).data)
    finally:
        a.shutdown()
        b.shutdown()
