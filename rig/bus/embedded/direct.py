"""Direct delivery, the embedded bus's fast path in ``ideal`` timing.

In ``ideal`` timing a frame is delivered at once, so the server has nothing to
schedule; passing every frame through it would cost two extra process
wake-ups per frame.  Instead each node owns a FIFO (a named pipe) and a
sender writes each record straight into every other node's FIFO.  One lock,
``flock`` on the channel's bus file, is held for the writes: so every node's
FIFO receives the frames in one global order, and the timestamp taken under
the lock rises along it.  A node blocked on the lock sleeps in the kernel;
nothing spins.

The bus file (``<channel>.bus`` beside the server's socket) is a small shared
table::

    magic 8s | generation u64 | frames u64 | rx_overruns u64 | 64 x (state u8, pid u32, token u64)

A node takes a free slot under the lock and bumps ``generation``; senders
reopen their FIFO list when it changed.  A FIFO whose reader died gives EPIPE
(its reader held the only read end) and its slot is freed; the server frees
the slot of a node whose connection closed.  The server is a member too: it
reads its copy in batches to count every frame for ``rig bus
stats``, and relays between direct nodes and nodes on its socket (none, with
this package's client).

The per-frame steps (lock, write to each FIFO, count; wait, read, parse) also
exist in C, :mod:`rig.bus.embedded._fast`, which pip builds where there is a
compiler: a node's plain classic frames go through its ``Sender`` and its
receives through a ``Receiver`` (see ``client.py``).  They follow this file's
rules; anything unusual (another kind of frame, a full FIFO, a dead reader, a
new member) comes back here.  ``HILRIG_PURE_PYTHON=1`` keeps all of it in
Python.

A receiver that does not read fills its FIFO (1 MiB, about 30,000 frames); a
sender waits up to :data:`FULL_WAIT_S` for room, as a node waits on a
saturated bus, then drops the frame for that receiver only and counts an rx
overrun; it does not wait for that receiver again until a write succeeds.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import mmap
import os
import select
import stat
import struct
import time
from pathlib import Path
from typing import Any, Iterator

from rig.bus.embedded import wire
from rig.errors import BusError

MAGIC = b"hilrigD1"
HEAD = struct.Struct("<8sQQQ")  # magic, generation, frames, rx_overruns
_GEN = struct.Struct("<Q")  # at 8
_COUNTS = struct.Struct("<QQ")  # at 16: frames, rx_overruns
SLOT = struct.Struct("<BxxxIQ")  # state, pid, token
MAX_NODES = 64
SIZE = HEAD.size + MAX_NODES * SLOT.size
PIPE_SIZE = 1 << 20
FULL_WAIT_S = 0.2
_FREE, _USED, _COUNTER = 0, 1, 2  # slot states; _COUNTER: the server, written last


def available() -> bool:
    """Named pipes and flock exist here (POSIX); elsewhere the server relays."""
    return hasattr(os, "mkfifo") and wire.use_unix()


def bus_file(channel: str) -> Path:
    return wire.runtime_dir() / f"{channel}.bus"


def fifo_dir(channel: str) -> Path:
    return wire.runtime_dir() / f"{channel}.rx"


def create(channel: str) -> None:
    """A fresh bus file and FIFO folder for a server that starts (stale ones go)."""
    path, rx = bus_file(channel), fifo_dir(channel)
    rx.mkdir(mode=0o700, exist_ok=True)
    for stale in rx.iterdir():
        stale.unlink(missing_ok=True)
    tmp = path.with_suffix(".bus.tmp")
    tmp.write_bytes(HEAD.pack(MAGIC, 0, 0, 0) + bytes(SIZE - HEAD.size))
    tmp.replace(path)  # a node of a killed server keeps the old inode, not this one


def remove(channel: str) -> None:
    bus_file(channel).unlink(missing_ok=True)
    rx = fifo_dir(channel)
    if rx.is_dir():
        for f in rx.iterdir():
            f.unlink(missing_ok=True)
        try:
            rx.rmdir()
        except OSError:
            pass


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class DirectPort:
    """One node's membership: its FIFO to read, the others' FIFOs to write."""

    def __init__(self, channel: str, counter: bool = False) -> None:
        """``counter``: the server's membership, only counting: others write to it last."""
        self.channel = channel
        self._state = _COUNTER if counter else _USED
        self.token = int.from_bytes(os.urandom(8), "little") or 1
        self._fifo = fifo_dir(channel) / f"{self.token:016x}"
        self._fd = -1
        self._peers: dict[int, int] = {}  # token -> write fd of its FIFO
        self._peer_fds: tuple[int, ...] = ()  # its values, for the C path
        self.fast = wire.fast_module()  # the C path, or None
        self._sender: Any = None  # the C path's sender, told of each new member table
        self._lagging: set[int] = set()
        self._generation = -1
        try:
            self._busfd = os.open(bus_file(channel), os.O_RDWR)
        except OSError as exc:
            raise BusError(f"embedded bus channel {channel!r}: cannot open its bus file: "
                           f"{exc}") from exc
        try:
            self._map = mmap.mmap(self._busfd, SIZE)
            if HEAD.unpack_from(self._map)[0] != MAGIC:
                raise BusError(f"embedded bus channel {channel!r}: "
                               f"{bus_file(channel)} is not a bus file")
            os.mkfifo(self._fifo, 0o600)
            # read-write: the FIFO never reads end-of-file while no writer has it open,
            # and when this process dies the last reader goes, so writers get EPIPE
            self._fd = os.open(self._fifo, os.O_RDWR | os.O_NONBLOCK)
            try:
                fcntl.fcntl(self._fd, fcntl.F_SETPIPE_SZ, PIPE_SIZE)
            except OSError:
                pass  # the default 64 KiB still works; a slow reader overruns sooner
            with self._locked():
                self.slot = self._take_slot()
        except BaseException:
            self.close()
            raise

    # -- membership ------------------------------------------------------------
    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        """Hold the bus file's lock (membership changes); it sleeps while another holds it."""
        fcntl.flock(self._busfd, fcntl.LOCK_EX)  # EINTR is retried by Python (PEP 475)
        try:
            yield
        finally:
            fcntl.flock(self._busfd, fcntl.LOCK_UN)

    def _take_slot(self) -> int:
        m, pid = self._map, os.getpid()
        for i in range(MAX_NODES):
            off = HEAD.size + i * SLOT.size
            state, owner, _ = SLOT.unpack_from(m, off)
            if state == _FREE or not _alive(owner):
                SLOT.pack_into(m, off, self._state, pid, self.token)
                self._bump()
                return i
        raise BusError(f"embedded bus channel {self.channel!r}: {MAX_NODES} nodes already")

    def _bump(self) -> None:
        magic, gen, frames, overruns = HEAD.unpack_from(self._map)
        HEAD.pack_into(self._map, 0, magic, gen + 1, frames, overruns)

    def _free(self, token: int) -> None:
        """Free ``token``'s slot (under the lock)."""
        for i in range(MAX_NODES):
            off = HEAD.size + i * SLOT.size
            state, _pid, tok = SLOT.unpack_from(self._map, off)
            if state != _FREE and tok == token:
                SLOT.pack_into(self._map, off, _FREE, 0, 0)
                self._bump()
        self._forget(token)

    def _forget(self, token: int) -> None:
        fd = self._peers.pop(token, None)
        if fd is not None:
            os.close(fd)
            self._peers_changed()
        self._lagging.discard(token)

    def free_slot(self, token: int) -> None:
        """Free a node's slot from outside it (the server, when its connection closed)."""
        with self._locked():
            self._free(token)
        (fifo_dir(self.channel) / f"{token:016x}").unlink(missing_ok=True)

    def _refresh(self) -> None:
        nodes, counters = {}, {}
        for i in range(MAX_NODES):
            state, _pid, tok = SLOT.unpack_from(self._map, HEAD.size + i * SLOT.size)
            if state != _FREE and tok != self.token:
                (counters if state == _COUNTER else nodes)[tok] = None
        live = nodes | counters  # nodes first: a waiting receiver wakes one write sooner
        for tok in [t for t in self._peers if t not in live]:
            self._forget(tok)
        for tok in live:
            if tok in self._peers:
                continue
            try:
                self._peers[tok] = os.open(fifo_dir(self.channel) / f"{tok:016x}",
                                           os.O_WRONLY | os.O_NONBLOCK)
            except OSError:  # ENXIO: no reader; ENOENT: gone: a dead node's slot
                self._free(tok)
        self._peers = {tok: self._peers[tok] for tok in live if tok in self._peers}
        self._generation = HEAD.unpack_from(self._map)[1]
        self._peers_changed()

    def _peers_changed(self) -> None:
        self._peer_fds = tuple(self._peers.values())
        if self._sender is not None:
            self._sender.set_peers(self._peer_fds, self._generation)

    # -- the per-frame path -------------------------------------------------------
    def send(self, flags: int, dlc: int, aid: int, data: bytes, timeout: float | None,
             own: bool = False) -> float:
        """Write one frame to every other member, in the global order; its bus time.

        ``own``: also into this node's FIFO, marked as its own (python-can's
        ``receive_own_messages``), in its place in the order.
        """
        busfd = self._busfd
        fcntl.flock(busfd, fcntl.LOCK_EX)
        try:
            if _GEN.unpack_from(self._map, 8)[0] != self._generation:
                self._refresh()
            now = time.monotonic()
            self._deliver(now, flags, dlc, aid, data, timeout, own, None)
        finally:
            fcntl.flock(busfd, fcntl.LOCK_UN)
        return now

    def sender(self, own: bool, parser: Any) -> Any:
        """The C path for this node's plain classic frames (``_fast.Sender``), or None.

        ``parser``: the client's ``_fast.Parser`` (or None); the sender reads
        the fields of messages of its classes straight from their slots.

        It writes as :meth:`send` does, and keeps to this port's member table
        (the port tells it of every change); it leaves every other frame, and
        every send while a member lags, to :meth:`send`.
        """
        if self.fast is None:
            return None
        if self._sender is None:
            self._sender = self.fast.Sender(self._busfd, self._map, self._lagging,
                                            self._fd if own else -1, parser)
            self._sender.set_peers(self._peer_fds, self._generation)
        return self._sender

    def finish(self, got: tuple[float, list[tuple[int, int]]], flags: int, dlc: int,
               aid: int, data: bytes, timeout: float | None, own: bool) -> float:
        """The rest of a C send that could not write to some members; it holds the lock."""
        now, failed = got
        try:
            tokens = tuple(self._peers)
            self._deliver(now, flags, dlc, aid, data, timeout, own,
                          [(tokens[i], self._peer_fds[i], err) for i, err in failed])
        finally:
            fcntl.flock(self._busfd, fcntl.LOCK_UN)
        return now

    def _deliver(self, now: float, flags: int, dlc: int, aid: int, data: bytes,
                 timeout: float | None, own: bool,
                 failed: list[tuple[int, int, int]] | None) -> None:
        """Under the lock: the record to every member, own copy, counters.

        ``failed``: None to write to every member here; else the C path wrote
        the rest and these (token, fd, errno) are what it could not.
        """
        rec = wire.HEADER.pack(wire.FRAME, flags, dlc, len(data), aid, now, now) + data
        if failed is None:
            failed, write = [], os.write
            for tok, fd in self._peers.items():
                try:
                    write(fd, rec)
                except (BlockingIOError, BrokenPipeError) as exc:
                    failed.append((tok, fd, exc.errno))
                    continue
                if self._lagging:
                    self._lagging.discard(tok)
        lost, dead = 0, []
        for tok, fd, err in failed:
            if err == errno.EPIPE:
                dead.append(tok)  # freed after the loop: it changes the peer table
            elif err != errno.EAGAIN:
                raise OSError(err, os.strerror(err))
            elif not self._wait_room(tok, fd, rec, timeout):
                lost += 1
        for tok in dead:
            self._free(tok)
        if own:
            try:
                os.write(self._fd, wire.HEADER.pack(wire.FRAME, flags | wire.OWN, dlc,
                                                    len(data), aid, now, now) + data)
            except BlockingIOError:
                lost += 1  # this node does not read its own FIFO
        frames, overruns = _COUNTS.unpack_from(self._map, 16)
        _COUNTS.pack_into(self._map, 16, frames + 1, overruns + lost)

    def _wait_room(self, tok: int, fd: int, rec: bytes, timeout: float | None) -> bool:
        """Wait (bounded) for a full FIFO to take ``rec``; False: dropped for that node."""
        if tok in self._lagging:
            return False
        limit = FULL_WAIT_S if timeout is None else min(FULL_WAIT_S, timeout)
        deadline = time.monotonic() + limit
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([], [fd], [], left)[1]:
                self._lagging.add(tok)
                return False
            try:
                os.write(fd, rec)
                return True
            except BlockingIOError:
                continue  # another writer's wake-up; the room went again
            except BrokenPipeError:
                return False

    def fileno(self) -> int:
        return self._fd

    def drain(self) -> bytes:
        """Everything waiting in this node's FIFO (b"" if nothing)."""
        chunks = []
        while True:
            try:
                data = os.read(self._fd, 1 << 16)
            except BlockingIOError:
                break
            if not data:
                break
            chunks.append(data)
            if len(data) < 1 << 16:
                break
        return b"".join(chunks)

    def counters(self) -> tuple[int, int]:
        """(frames sent on the bus, rx overruns) since the bus file was made."""
        _magic, _gen, frames, overruns = HEAD.unpack_from(self._map)
        return frames, overruns

    def close(self) -> None:
        if getattr(self, "_map", None) is not None and not self._map.closed:
            try:
                with self._locked():
                    self._free(self.token)
            except (OSError, ValueError):
                pass
        for fd in self._peers.values():
            os.close(fd)
        self._peers.clear()
        self._peer_fds = ()
        if self._sender is not None:
            self._sender.close()  # it holds the map: release it before the map closes
            self._sender = None
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        try:
            if stat.S_ISFIFO(os.stat(self._fifo).st_mode):
                os.unlink(self._fifo)
        except OSError:
            pass
        if getattr(self, "_map", None) is not None and not self._map.closed:
            self._map.close()
        if self._busfd >= 0:
            os.close(self._busfd)
            self._busfd = -1
