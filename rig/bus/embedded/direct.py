"""Direct delivery: frames go node to node, never through the server.

Passing every frame through the server would cost two extra process
wake-ups per frame.  Instead each node owns a FIFO (a named pipe) and a
sender writes each record straight into every other node's FIFO.  One lock,
``flock`` on the channel's bus file, is held for the writes: so every node's
FIFO receives the frames in one global order, and the timestamp taken under
the lock rises along it.  A node blocked on the lock sleeps in the kernel;
nothing spins.

In ``bitrate`` timing (a ``timed`` port) the record holds the send time, the
sender writes it into its own FIFO too (marked OWN), so every FIFO holds
every submission, and each member runs the timeline on it
(:mod:`rig.bus.embedded.timeline`); send times rise strictly (the last one
is kept in the bus file), and :meth:`DirectPort.sync` (lock, stamp, drain)
tells a member that it has read every frame sent so far.

The bus file (``<channel>.bus`` beside the server's socket) is a small shared
table::

    magic 8s | generation u64 | frames u64 | rx_overruns u64 | 64 x (state u8, pid u32, token u64)
    | 64 x overruns u64 (of the slot's reader) | last send time f64

A node takes a free slot under the lock and bumps ``generation``; senders
reopen their FIFO list when it changed.  A freed slot keeps its pid and its
overrun count until it is taken again (never-used slots are taken first), so
the server can still say who lost frames after that node left.  A FIFO whose reader died gives EPIPE
(its reader held the only read end) and its slot is freed; the server frees
the slot of a node whose connection closed.  The server is a member too: it
reads its copy in batches to count every frame for ``rig bus
stats``, and relays between direct nodes and nodes on its socket (none, with
this package's client).

The per-frame steps (lock, write to each FIFO, count; wait, read, parse) also
exist in C, :mod:`rig.bus.embedded._fast`, which pip builds where there is a
compiler: in ``ideal`` timing a node's plain classic frames go through its
``Sender`` and its receives through a ``Receiver`` (see ``client.py``).  They follow this file's
rules; anything unusual (another kind of frame, a full FIFO, a dead reader, a
new member) comes back here.  ``HILRIG_PURE_PYTHON=1`` keeps all of it in
Python.

A receiver that does not read fills its FIFO (1 MiB, about 30,000 frames);
then every frame it misses is its rx overrun, as a CAN controller's full
receive buffer: the write fails at once (the FIFOs are non-blocking), the
sender counts it in that receiver's slot and goes on.  No sender ever waits
for a receiver, so a node that stops reading delays no one else.

Every file here is made without following a link (``O_NOFOLLOW``,
``O_EXCL``, ``mkfifo``) in the private runtime directory (see
:func:`rig.bus.embedded.wire.runtime_dir`), FIFOs mode 0600.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import math
import mmap
import os
import stat
import struct
import time
from pathlib import Path
from typing import Any, Iterator

from rig.bus.embedded import ceiling, holding, wire
from rig.errors import BusDeadError, BusError

MAGIC = b"hilrigD3"
HEAD = struct.Struct("<8sQQQ")  # magic, generation, frames, rx_overruns
_GEN = struct.Struct("<Q")  # at 8
_COUNTS = struct.Struct("<QQ")  # at 16: frames, rx_overruns
SLOT = struct.Struct("<BxxxIQ")  # state, pid, token
MAX_NODES = 64
OVERRUN = struct.Struct("<Q")  # a slot's reader's lost frames, in the array after the slots
OVERRUNS_AT = HEAD.size + MAX_NODES * SLOT.size
STAMP = struct.Struct("<d")  # the last send time (or sync) taken under the lock
STAMP_AT = OVERRUNS_AT + MAX_NODES * OVERRUN.size
SIZE = STAMP_AT + STAMP.size
PIPE_SIZE = 1 << 20
QUEUE_FRAMES = PIPE_SIZE // (wire.HEADER.size + 8)  # classic frames a receiver's FIFO holds
_OPEN = os.O_NOFOLLOW | os.O_CLOEXEC if hasattr(os, "O_NOFOLLOW") else 0
# a member's FIFO that no one reads (ENXIO), that is gone (ENOENT) or a symlink put in its
# place (ELOOP): a dead node's slot, freed
_NO_LIVE_FIFO = frozenset({errno.ENXIO, errno.ENOENT, errno.ELOOP})
_FREE, _USED, _COUNTER = 0, 1, 2  # slot states; _COUNTER: the server, written last


def available() -> bool:
    """Named pipes and flock exist here (POSIX); elsewhere the server relays."""
    return hasattr(os, "mkfifo") and wire.use_unix()


def bus_file(channel: str) -> Path:
    return wire.runtime_dir() / f"{channel}.bus"


def fifo_dir(channel: str) -> Path:
    return wire.runtime_dir() / f"{channel}.rx"


def _open_dir(rx: Path) -> int | None:
    """An fd of the FIFO folder itself, never of a link's target (None: no folder there)."""
    try:
        return os.open(rx, os.O_RDONLY | os.O_DIRECTORY | _OPEN)
    except FileNotFoundError:
        return None
    except OSError as exc:
        if exc.errno in (errno.ELOOP, errno.ENOTDIR):
            os.unlink(rx)  # a link or a file in our private folder: only that entry goes
            return None
        raise


def _empty(dfd: int) -> None:
    """Unlink every entry of the folder open as ``dfd`` (entries only, no link followed)."""
    for name in os.listdir(dfd):
        with contextlib.suppress(FileNotFoundError, IsADirectoryError, PermissionError):
            os.unlink(name, dir_fd=dfd)


def create(channel: str) -> None:
    """A fresh bus file and FIFO folder for a server that starts (stale ones go)."""
    path, rx = bus_file(channel), fifo_dir(channel)
    dfd = _open_dir(rx)
    if dfd is None:
        os.mkdir(rx, 0o700)
        dfd = os.open(rx, os.O_RDONLY | os.O_DIRECTORY | _OPEN)
    try:
        st = os.fstat(dfd)
        if st.st_uid != os.getuid():
            raise BusError(f"embedded bus channel {channel!r}: {rx} belongs to uid "
                           f"{st.st_uid}, not to this user; refusing it")
        os.fchmod(dfd, 0o700)
        _empty(dfd)
    finally:
        os.close(dfd)
    tmp = path.with_suffix(".bus.tmp")
    tmp.unlink(missing_ok=True)  # a leftover (or a planted link): the entry, not its target
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _OPEN, 0o600)
    try:
        os.write(fd, HEAD.pack(MAGIC, 0, 0, 0) + bytes(SIZE - HEAD.size))
    finally:
        os.close(fd)
    os.replace(tmp, path)  # a node of a killed server keeps the old inode, not this one


def remove(channel: str) -> None:
    bus_file(channel).unlink(missing_ok=True)
    rx = fifo_dir(channel)
    dfd = _open_dir(rx)
    if dfd is not None:
        try:
            _empty(dfd)
        finally:
            os.close(dfd)
        with contextlib.suppress(OSError):
            rx.rmdir()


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

    def __init__(self, channel: str, counter: bool = False, timed: bool = False) -> None:
        """``counter``: the server's membership, only counting: others write to it last.

        ``timed``: ``bitrate`` timing: every send also goes into this node's
        own FIFO (for its timeline), under a send time that rises strictly.
        """
        self.channel = channel
        self.timed = timed
        self._state = _COUNTER if counter else _USED
        self.token = int.from_bytes(os.urandom(8), "little") or 1
        self._fifo = fifo_dir(channel) / f"{self.token:016x}"
        self._fd = -1
        self._peers: dict[int, int] = {}  # token -> write fd of its FIFO
        self._peer_fds: tuple[int, ...] = ()  # its values, for the C path
        self._slots: dict[int, int] = {}  # token -> its slot (where its overruns count)
        self._counters: set[int] = set()  # the server's token(s)
        self._server_died = False  # timed: its FIFO met EPIPE; every send fails from then on
        self.fast = wire.fast_module()  # the C path, or None
        ceiling.tell(self.fast)  # the lock's, for a holder on the normal scheduler
        holding.defer(self.fast)  # Ctrl-Z waits until this process lets go of the lock
        self._sender: Any = None  # the C path's sender, told of each new member table
        self._generation = -1
        self._seen: dict[int, tuple[int, int]] = {}  # slot -> (pid, overruns) at the last look
        self._busfd = wire.open_private(bus_file(channel), os.O_RDWR)
        self._syncfd = -1
        try:
            if timed:  # a second description: flock excludes this process's sends from it
                self._syncfd = wire.open_private(bus_file(channel), os.O_RDWR)
            if os.fstat(self._busfd).st_size < SIZE:
                raise BusError(f"embedded bus channel {channel!r}: "
                               f"{bus_file(channel)} is not a bus file (too short)")
            self._map = mmap.mmap(self._busfd, SIZE)
            if HEAD.unpack_from(self._map)[0] != MAGIC:
                raise BusError(f"embedded bus channel {channel!r}: "
                               f"{bus_file(channel)} is not a bus file of this version")
            os.mkfifo(self._fifo, 0o600)  # EEXIST rather than follow anything there
            # read-write: the FIFO never reads end-of-file while no writer has it open,
            # and when this process dies the last reader goes, so writers get EPIPE
            self._fd = os.open(self._fifo, os.O_RDWR | os.O_NONBLOCK | _OPEN)
            os.fchmod(self._fd, 0o600)  # whatever the umask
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
        """Hold the bus file's lock (a send, a membership change) at the ceiling
        (rig.bus.embedded.ceiling), counted for a terminal stop (rig.bus.embedded.holding);
        it sleeps while another holds it."""
        with ceiling.boosted(), holding.locked(self._busfd, self.fast):
            yield

    def _take_slot(self) -> int:
        m, pid = self._map, os.getpid()
        # never-used slots first: a freed one keeps its reader's overruns for the server
        free = [i for i in range(MAX_NODES)
                if SLOT.unpack_from(m, HEAD.size + i * SLOT.size)[1] == 0]
        for i in free + [i for i in range(MAX_NODES) if i not in free]:
            off = HEAD.size + i * SLOT.size
            state, owner, _ = SLOT.unpack_from(m, off)
            if state == _FREE or not _alive(owner):
                OVERRUN.pack_into(m, OVERRUNS_AT + i * OVERRUN.size, 0)
                SLOT.pack_into(m, off, self._state, pid, self.token)
                self._bump()
                return i
        raise BusError(f"embedded bus channel {self.channel!r}: {MAX_NODES} nodes already")

    def slot_pid(self, token: int) -> int | None:
        """The pid holding ``token``'s slot (None: no such member)."""
        return next((pid for tok, pid, _ in self.members() if tok == token), None)

    def members(self) -> list[tuple[int, int, bool]]:
        """``(token, pid, counter)`` of every member: its FIFO's name is the token in hex."""
        out = []
        for i in range(MAX_NODES):
            state, pid, tok = SLOT.unpack_from(self._map, HEAD.size + i * SLOT.size)
            if state != _FREE:
                out.append((tok, pid, state == _COUNTER))
        return out

    def new_overruns(self) -> dict[int, int]:
        """Frames each reader (by pid) lost since the last call; freed slots count too."""
        out: dict[int, int] = {}
        for i in range(MAX_NODES):
            _state, pid, _tok = SLOT.unpack_from(self._map, HEAD.size + i * SLOT.size)
            lost = OVERRUN.unpack_from(self._map, OVERRUNS_AT + i * OVERRUN.size)[0]
            seen_pid, seen = self._seen.get(i, (0, 0))
            delta = lost - seen if seen_pid == pid and lost >= seen else lost  # a new owner
            if pid and delta:
                out[pid] = out.get(pid, 0) + delta
            self._seen[i] = (pid, lost)
        return out

    def _overrun(self, slot: int) -> None:
        """One frame lost by the reader of ``slot`` (under the lock)."""
        off = OVERRUNS_AT + slot * OVERRUN.size
        OVERRUN.pack_into(self._map, off, OVERRUN.unpack_from(self._map, off)[0] + 1)

    def _bump(self) -> None:
        magic, gen, frames, overruns = HEAD.unpack_from(self._map)
        HEAD.pack_into(self._map, 0, magic, gen + 1, frames, overruns)

    def _free(self, token: int) -> None:
        """Free ``token``'s slot (under the lock)."""
        for i in range(MAX_NODES):
            off = HEAD.size + i * SLOT.size
            state, pid, tok = SLOT.unpack_from(self._map, off)
            if state != _FREE and tok == token:
                SLOT.pack_into(self._map, off, _FREE, pid, 0)  # its pid names its overruns
                self._bump()
        self._forget(token)

    def _forget(self, token: int) -> None:
        fd = self._peers.pop(token, None)
        self._slots.pop(token, None)
        if fd is not None:
            os.close(fd)
            self._peers_changed()

    def free_slot(self, token: int) -> None:
        """Free a node's slot from outside it (the server, when its connection closed)."""
        with self._locked():
            self._free(token)
        (fifo_dir(self.channel) / f"{token:016x}").unlink(missing_ok=True)

    def _open_peer(self, tok: int) -> int | None:
        """The write end of ``tok``'s FIFO, non-blocking; None if it is no live FIFO.

        Any other failure (no descriptor left, no permission) is this node's own:
        it is raised, and the peer keeps its slot.
        """
        try:
            fd = os.open(fifo_dir(self.channel) / f"{tok:016x}",
                         os.O_WRONLY | os.O_NONBLOCK | _OPEN)
        except OSError as exc:
            if exc.errno in _NO_LIVE_FIFO:
                return None
            raise
        if not stat.S_ISFIFO(os.fstat(fd).st_mode):
            os.close(fd)
            return None
        return fd

    def _refresh(self) -> None:
        nodes, counters = {}, {}
        for i in range(MAX_NODES):
            state, _pid, tok = SLOT.unpack_from(self._map, HEAD.size + i * SLOT.size)
            if state != _FREE and tok != self.token:
                (counters if state == _COUNTER else nodes)[tok] = i
        live = nodes | counters  # nodes first: a waiting receiver wakes one write sooner
        self._counters = set(counters)
        for tok in [t for t in self._peers if t not in live]:
            self._forget(tok)
        failed: OSError | None = None
        for tok in live:
            if tok in self._peers:
                continue
            try:
                fd = self._open_peer(tok)
            except OSError as exc:
                failed = failed or exc
                continue
            if fd is None:
                self._server_died |= self.timed and tok in counters
                self._free(tok)
            else:
                self._peers[tok] = fd
        self._peers = {tok: self._peers[tok] for tok in live if tok in self._peers}
        self._slots = {tok: live[tok] for tok in self._peers}
        # a peer not opened: the next send refreshes again (and fails again until it can open it)
        self._generation = HEAD.unpack_from(self._map)[1] if failed is None else -1
        self._peers_changed()
        if failed is not None:
            raise failed

    def _peers_changed(self) -> None:
        self._peer_fds = tuple(self._peers.values())
        if self._sender is not None and self._server_died:
            self._sender.close()  # it hands every send to the Python path, which fails it
        elif self._sender is not None:
            self._sender.set_peers(self._peer_fds, self._generation,
                                   tuple(self._slots[t] for t in self._peers))

    # -- the per-frame path -------------------------------------------------------
    def send(self, flags: int, dlc: int, aid: int, data: bytes, timeout: float | None,
             own: bool = False) -> float:
        """Write one frame to every other member, in the global order; its bus time.

        ``own``: also into this node's FIFO, marked as its own (python-can's
        ``receive_own_messages``), in its place in the order.  ``timeout`` is
        python-can's; unused: a send never waits for a reader.
        """
        with self._locked():
            if _GEN.unpack_from(self._map, 8)[0] != self._generation:
                self._refresh()
            if self._server_died:
                raise BusDeadError(f"embedded bus channel {self.channel!r}: the bus server died")
            now = self._stamp() if self.timed else time.monotonic()
            self._deliver(now, flags, dlc, aid, data, own, None)
        return now

    def _stamp(self) -> float:
        """Under the lock: now, strictly after every send time and sync taken before."""
        now = time.monotonic()
        last = STAMP.unpack_from(self._map, STAMP_AT)[0]
        if not now > last:
            now = math.nextafter(last, math.inf)
        STAMP.pack_into(self._map, STAMP_AT, now)
        return now

    def sync(self) -> tuple[float, bytes]:
        """Take the lock, read the clock, drain this FIFO: every frame sent by then is read.

        A sender reads its send time under the lock and writes every copy
        before it lets go; the time taken here is stamped too, so any later
        send is strictly later.  (The lock is this port's own file
        description: a sending thread of this process excludes it too.)
        """
        with ceiling.boosted(), holding.locked(self._syncfd, self.fast):
            now = self._stamp()
            return now, self.drain()

    def sync_args(self) -> tuple[int, mmap.mmap, int]:
        """What :meth:`sync` uses, for the C timeline (``_fast.Timed``): lock, map, stamp's offset."""
        return self._syncfd, self._map, STAMP_AT

    def sender(self, own: bool, parser: Any, bitrate: int = 0) -> Any:
        """The C path for this node's plain classic frames (``_fast.Sender``), or None.

        ``parser``: the client's ``_fast.Parser`` (or None); the sender reads
        the fields of messages of its classes straight from their slots.
        ``bitrate``: a timed port's (its sender keeps the node's TX FIFO).

        It writes as :meth:`send` does (a full FIFO: that reader's overrun,
        counted; timed: the send time stamped as :meth:`_stamp` does, the own
        copy always), and keeps to this port's member table (the port tells it
        of every change); it leaves every other frame to :meth:`send`.
        """
        if self.fast is None:
            return None
        if self._sender is None:
            timed = (STAMP_AT, bitrate, own) if self.timed else ()
            self._sender = self.fast.Sender(self._busfd, self._map,
                                            self._fd if own or self.timed else -1,
                                            self.slot, OVERRUNS_AT, parser, *timed)
            self._sender.set_peers(self._peer_fds, self._generation,
                                   tuple(self._slots[t] for t in self._peers))
        return self._sender

    def finish(self, got: tuple[float, list[tuple[int, int]]], flags: int, dlc: int,
               aid: int, data: bytes, timeout: float | None, own: bool) -> float:
        """The rest of a C send that met a dead reader (EPIPE); it holds the lock."""
        now, failed = got
        with ceiling.boosted():
            try:
                tokens = tuple(self._peers)
                self._deliver(now, flags, dlc, aid, data, own,
                              [(tokens[i], self._peer_fds[i], err) for i, err in failed])
            finally:
                holding.unlock(self._busfd, self.fast)  # the C path returned holding it
        return now

    def _deliver(self, now: float, flags: int, dlc: int, aid: int, data: bytes,
                 own: bool, failed: list[tuple[int, int, int]] | None) -> None:
        """Under the lock: the record to every member, own copy, counters.

        ``failed``: None to write to every member here; else the C path wrote
        the rest (and counted the full FIFOs) and these (token, fd, errno) are
        what it could not.  A full FIFO is its reader's overrun, never a wait.
        """
        rec = wire.HEADER.pack(wire.FRAME, flags, dlc, len(data), aid, now, now) + data
        lost = 0
        if failed is None:
            failed, write = [], os.write
            for tok, fd in self._peers.items():
                try:
                    write(fd, rec)
                except BlockingIOError:
                    self._overrun(self._slots[tok])  # that reader is behind: it alone loses
                    lost += 1
                except OSError as exc:
                    failed.append((tok, fd, exc.errno))
        dead = []
        for tok, _fd, err in failed:
            if err != errno.EPIPE:
                raise OSError(err, os.strerror(err))
            dead.append(tok)  # freed after the loop: it changes the peer table
        for tok in dead:
            self._server_died |= self.timed and tok in self._counters
            self._free(tok)
        if self._server_died:  # a timed bus without its server: as a relayed one, sends fail
            raise BusDeadError(f"embedded bus channel {self.channel!r}: the bus server died")
        if own or self.timed:  # timed: its timeline needs every frame, its own too
            try:
                os.write(self._fd, wire.HEADER.pack(wire.FRAME, flags | wire.OWN, dlc,
                                                    len(data), aid, now, now) + data)
            except BlockingIOError:
                if own:  # a node that only sends never reads: not a loss to count
                    self._overrun(self.slot)  # this node does not read its own FIFO
                    lost += 1
        frames, overruns = _COUNTS.unpack_from(self._map, 16)
        _COUNTS.pack_into(self._map, 16, frames + 1, overruns + lost)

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
        if self._syncfd >= 0:
            os.close(self._syncfd)
            self._syncfd = -1
