"""The embedded bus server: one process per channel: settings, counters, relaying.

Run ``python -m rig.bus.embedded.server --channel rig0`` (or ``rig bus serve``);
clients start one themselves (``--auto``: it exits ``--linger`` seconds after
its last node leaves).  One thread, one ``select`` call: it sleeps until a
record arrives or the frame on the wire reaches its end (``select`` because
its timeout has microsecond resolution, epoll's only milliseconds).

Nodes write frames straight to each other (:mod:`rig.bus.embedded.direct`);
the server is a member that counts them (``rig bus stats``), reading its
copy in batches, and relays for nodes that only speak its socket.  In
``bitrate`` timing every member, this server too, runs the same
:class:`~rig.bus.embedded.timeline.Timeline` on the one order of
submissions: arbitration when the bus falls idle, each frame held for its
``bitlen`` bit time; in ``ideal`` timing a frame is on the bus at its send
time, ``sof == eof``.  With ``--relay`` (``direct_delivery=False``) every
frame goes through this server's socket instead; in ``bitrate`` timing the
server then runs the timeline alone, taking each frame at its send time
(stamped by the client on the shared CLOCK_MONOTONIC) and delivering it at
its end of frame.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import faulthandler
import json
import os
import select
import signal
import socket
import sys
import time
import traceback
from collections import Counter, deque
from pathlib import Path
from typing import Any, Sequence

from rig.bus.embedded import direct, lockholder, messages, timeline, wire
from rig.bus.embedded.timeline import TX_QUEUE_LIMIT
from rig.errors import FrameError, RigError

OUT_LIMIT = 4 << 20  # bytes buffered for a node that does not read; beyond, it overruns
_HSIZE = wire.HEADER.size
# direct delivery: how often the server reads its copy to count it (a STATS request reads it first,
# so counts are exact when asked): in 100 ms batches it takes x0.69 the CPU of 20 ms ones (each
# wake-up starts on caches the loops have filled; docs/benchmarks.md)
DIRECT_BATCH_S = 0.1


class _Client:
    __slots__ = ("sock", "inbuf", "out", "greeted", "node", "own", "pending", "paused",
                 "token", "pid")

    def __init__(self, sock: socket.socket, pid: int = 0) -> None:
        self.sock = sock
        self.pid = pid  # its process (SO_PEERCRED), to name it in the overrun counts
        self.inbuf = bytearray()
        self.out = bytearray()
        self.greeted = False
        self.node = False
        self.own = False
        self.pending = 0
        self.paused = False
        self.token = 0  # a direct node's FIFO token (0: it receives through this socket)


class BusServer:
    """The bus of one channel; :meth:`serve` runs it until stopped."""

    def __init__(self, channel: str, *, bitrate: int = 1_000_000,
                 data_bitrate: int | None = None, fd: bool = False, timing: str = "bitrate",
                 auto_exit: bool = False, linger: float = 2.0, window: float = 1.0,
                 direct_delivery: bool = True) -> None:
        if timing not in wire.TIMINGS:
            raise RigError(f"timing {timing!r} is not one of {', '.join(wire.TIMINGS)}")
        self.channel = wire.check_channel(channel)
        self.bitrate = wire.check_bitrate(bitrate)
        self.data_bitrate = wire.check_bitrate(data_bitrate, "data bitrate") \
            if data_bitrate else self.bitrate
        self.fd, self.ideal = bool(fd), timing == "ideal"
        self.auto_exit, self.linger, self.window = auto_exit, linger, window
        self.direct = direct_delivery and direct.available()
        self._port: direct.DirectPort | None = None
        # bitrate timing: the bus timeline; direct, fed from this server's FIFO (a view)
        self._timeline = timeline.Timeline(self.bitrate, self.data_bitrate)
        self._view: timeline.View | None = None
        self._relayed: deque[_Client] = deque()  # socket nodes' frames sent direct, in order
        self._decided: deque[tuple[Any, timeline.Record, float, float]] = deque()  # relaying
        self._fbuf = bytearray()
        self._fskip = False  # the last read of the FIFO ended inside garbage
        self._clients: dict[socket.socket, _Client] = {}
        self._nodes: list[_Client] = []
        self._listener: socket.socket | None = None
        self._exit_at: float | None = None
        self.started = time.monotonic()
        # one bus time -> epoch offset for every node, so that all stamp a frame alike
        self.epoch_offset = messages.epoch_offset()
        self.frames = 0
        self.busy = 0.0
        self.per_id: Counter[str] = Counter()
        self.socket_frames = 0  # FRAME records read from or written to node sockets
        self.errors: Counter[str] = Counter()
        self._recent: deque[tuple[float, float]] = deque()
        self._overruns: Counter[int] = Counter()  # per reader's pid: frames it lost
        self._seen_overruns = 0  # the direct table's total at the last look per slot
        self._sock_id: tuple[int, int] | None = None  # (dev, inode) of the socket bound
        self._trace_left = 5  # tracebacks of unexpected errors written to the log

    # -- socket plumbing ---------------------------------------------------
    def bind(self) -> None:
        """Listen on the channel's address (the caller ensures no other server)."""
        path = wire.socket_path(self.channel)
        if wire.use_unix():
            _clear_stale_socket(self.channel, path)
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            old = os.umask(0o177)  # the socket file 0600 whatever the caller's umask
            try:
                with wire.unix_address(path) as address:
                    sock.bind(address)
            except BaseException:
                sock.close()
                raise
            finally:
                os.umask(old)
            st = os.lstat(path)
            self._sock_id = (st.st_dev, st.st_ino)
        else:
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.bind(("127.0.0.1", 0))
            tmp = path.with_suffix(".tmp")
            tmp.write_text(str(sock.getsockname()[1]))
            tmp.replace(path)
        sock.listen(64)
        sock.setblocking(False)
        self._listener = sock
        if self.direct:
            direct.create(self.channel)
            # it counts every frame; in bitrate timing it runs the timeline as every node does
            self._port = direct.DirectPort(self.channel, counter=True, timed=not self.ideal)
            if not self.ideal:
                self._view = timeline.View(self._timeline, self._port.sync,
                                           own_tag=self._relayed_sender, on_decide=self._count)

    def close(self) -> None:
        """Stop listening; remove the channel's files, unless a newer server has them now."""
        if self._listener is not None:
            self._listener.close()
            self._listener = None
            try:
                with wire.channel_lock(self.channel, remove=True):  # no starter meanwhile
                    self._remove_files()
            except (OSError, RigError) as exc:
                print(f"warning: channel {self.channel!r}: leftovers not removed: {exc}",
                      file=sys.stderr)
        if self._port is not None:
            self._port.close()
            self._port = None
        for sock in list(self._clients):
            sock.close()
        self._clients.clear()
        self._nodes.clear()

    def _remove_files(self) -> None:
        path = wire.socket_path(self.channel)
        if wire.use_unix():
            try:
                st = os.lstat(path)
            except FileNotFoundError:
                return
            if (st.st_dev, st.st_ino) != self._sock_id:
                return  # a newer server of the channel replaced this one's (stale) socket
        path.unlink(missing_ok=True)
        if self._port is not None:
            self._port.close()
            self._port = None
            direct.remove(self.channel)
        log = wire.runtime_dir() / f"{self.channel}.log"
        with contextlib.suppress(OSError):
            if os.lstat(log).st_size == 0:
                log.unlink()  # a server that had nothing to say leaves no log

    def serve(self) -> None:
        """Run until a signal, or (``auto_exit``) ``linger`` s after the last node left."""
        assert self._listener is not None, "bind() first"
        if self.auto_exit:
            self._exit_at = time.monotonic() + self.linger + 5.0  # the starter is connecting
        wake: float | None = None
        while True:
            now = time.monotonic()
            deadline = min((t for t in (wake, self._exit_at) if t is not None), default=None)
            if self._exit_at is not None and now >= self._exit_at:
                return
            readers = [self._listener] + [c.sock for c in self._clients.values() if not c.paused]
            if self._port is not None:
                if any(not c.token for c in self._nodes):
                    readers.append(self._port)  # a socket node waits for the frames
                    if self._view is not None:
                        wake = self._view.wake()  # its next frame's eof, or a decision
                        deadline = min((t for t in (wake, deadline) if t is not None),
                                       default=None)
                elif self._nodes:  # only counting: read in batches, not a wake-up per frame
                    wake = now + DIRECT_BATCH_S if wake is None else wake
                    deadline = wake if deadline is None else min(deadline, wake)
            writers = [c.sock for c in self._nodes if c.out]
            r, w, _ = select.select(readers, writers, [],
                                    None if deadline is None else max(0.0, deadline - now))
            now = time.monotonic()
            for sock in r:
                if sock is self._listener:
                    self._accept()
                elif sock in self._clients:
                    client = self._clients[sock]
                    try:
                        self._read(client, now)
                    except Exception:  # whatever a peer sent: it costs that peer alone
                        self._trace()
                        if client.sock in self._clients:
                            self._drop(client, "protocol_errors")
            if self._port is not None:
                if wake is not None and now >= wake or self._port in r:
                    self._read_direct(now)
                    wake = None
            elif not self.ideal:
                wake = self._advance(now)
            self._flush()

    def _accept(self) -> None:
        try:
            sock, _ = self._listener.accept()  # type: ignore[union-attr]
        except OSError:
            return
        pid = 0
        if hasattr(socket, "SO_PEERCRED") and sock.family == socket.AF_UNIX:
            pid, uid, _gid = wire.peer_credentials(sock)
            if uid != os.getuid():  # the socket is 0600: only root gets here as another user
                self.errors["protocol_errors"] += 1
                sock.close()
                return
        sock.setblocking(False)
        self._clients[sock] = _Client(sock, pid)

    def _trace(self) -> None:
        """Log the traceback of an unexpected error (the first few: the log stays small)."""
        if self._trace_left > 0:
            self._trace_left -= 1
            traceback.print_exc(file=sys.stderr)

    def _drop(self, client: _Client, error: str | None = None) -> None:
        if error:
            self.errors[error] += 1
        self._clients.pop(client.sock, None)
        if client.token and self._port is not None:
            self._port.free_slot(client.token)
        if client in self._nodes:
            self._nodes.remove(client)
            if not self._nodes and self.auto_exit:
                self._exit_at = time.monotonic() + self.linger
        client.sock.close()

    def _send(self, client: _Client, kind: int, flags: int = 0, aid: int = 0,
              t1: float = 0.0, t2: float = 0.0, payload: bytes = b"") -> None:
        client.out += wire.HEADER.pack(kind, flags, 0, len(payload), aid, t1, t2) + payload

    def _flush(self) -> None:
        for client in [c for c in self._clients.values() if c.out]:
            try:
                n = client.sock.send(client.out)
            except BlockingIOError:
                continue
            except OSError:
                self._drop(client)
                continue
            del client.out[:n]

    # -- records -------------------------------------------------------------
    def _read(self, client: _Client, now: float) -> None:
        try:
            data = client.sock.recv(1 << 18)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            self._flush_one(client)
            self._drop(client, "protocol_errors" if client.inbuf else None)  # cut mid-record
            return
        buf = client.inbuf
        buf += data
        off, n = 0, len(buf)
        while n - off >= _HSIZE:
            kind, flags, dlc, length, aid, t1, t2 = wire.HEADER.unpack_from(buf, off)
            if length > (wire.MAX_PAYLOAD if kind == wire.FRAME else wire.MAX_CONTROL_PAYLOAD):
                self._drop(client, "protocol_errors")
                return
            end = off + _HSIZE + length
            if end > n:
                break
            payload = bytes(buf[off + _HSIZE:end])
            off = end
            if kind == wire.FRAME and client.node:
                self._submit(client, aid, flags, dlc, payload, t1, now)
            elif kind == wire.HELLO and not client.greeted:
                problem = wire.check_hello(flags, dlc, length, aid, t1, t2)
                if problem is not None:
                    self._send(client, wire.REFUSE, payload=f"malformed hello: {problem}".encode())
                    self._flush_one(client)
                    self._drop(client, "protocol_errors")
                    return
                if not self._hello(client, flags, aid, t1, t2):
                    return
            elif kind == wire.JOIN and client.node and self._port is not None \
                    and len(payload) == 8 and not client.token \
                    and self._port.slot_pid(int.from_bytes(payload, "little")) == client.pid:
                client.token = int.from_bytes(payload, "little")  # frames reach it directly
            elif kind == wire.STATS and client.greeted:
                if self._port is not None:
                    self._read_direct(now, sync=True)  # the counts up to now
                self._send(client, wire.STATS, payload=json.dumps(self.stats(now)).encode())
            else:
                self._drop(client, "protocol_errors")
                return
        del buf[:off]

    def _read_direct(self, now: float, sync: bool = False) -> None:
        """Frames the direct nodes wrote: count them, pass them to socket nodes.

        Bitrate timing: into this server's view of the timeline; ``sync``, or
        a decision due that the frames read cannot settle: under the lock.
        """
        view = self._view
        if view is not None:
            self.errors["protocol_errors"] += view.feed(self._port.drain())  # type: ignore
            if sync or view.need_sync(now):
                self.errors["protocol_errors"] += view.sync()
            self._look_at_overruns()
            for tag, rec, sof, eof in view.due(time.monotonic()):
                self._finish(tag or None, rec, sof, eof)
            return
        buf = self._fbuf
        buf += self._port.drain()  # type: ignore[union-attr]
        self._look_at_overruns()
        # no sender writes garbage (each writes whole records): a process of this user
        # did; it is skipped and counted, never a crash
        records, used, bad, self._fskip = messages.split_frames(buf, self._fskip)
        del buf[:used]
        self.errors["protocol_errors"] += bad
        for flags, dlc, aid, sof, eof, data in records:  # ordered already: no arbitration
            rec = (flags & ~wire.OWN, dlc, aid, data)
            self._count(rec, sof, eof)
            self._finish(None, rec, sof, eof)

    def _relayed_sender(self) -> Any:
        """The socket node whose frame this server sent direct, as it comes back (OWN)."""
        return self._relayed.popleft() if self._relayed else None

    def _look_at_overruns(self) -> None:
        """Fold the direct table's per-reader losses into the per-pid counts (when they rose)."""
        port = self._port
        if port is None or port.counters()[1] == self._seen_overruns:
            return  # the common case: nobody lost a frame since the last look
        self._seen_overruns = port.counters()[1]
        for pid, lost in port.new_overruns().items():
            self._overruns[pid] += lost

    def _flush_one(self, client: _Client) -> None:
        try:
            client.sock.send(client.out)
        except OSError:
            pass

    def _hello(self, client: _Client, flags: int, bitrate: int, data_bitrate: float,
               version: float) -> bool:
        problems = []
        if version != wire.VERSION:
            problems.append(f"protocol version {version:g}, server speaks {wire.VERSION}")
        if bitrate and bitrate != self.bitrate:
            problems.append(f"bitrate {bitrate} asked, bus runs at {self.bitrate}")
        if data_bitrate and data_bitrate != self.data_bitrate:
            problems.append(f"data bitrate {int(data_bitrate)} asked, bus runs at "
                            f"{self.data_bitrate}")
        if flags & wire.H_FD_GIVEN and bool(flags & wire.H_FD) != self.fd:
            problems.append(f"fd={bool(flags & wire.H_FD)} asked, bus is "
                            f"{'CAN FD' if self.fd else 'classic CAN'}")
        if flags & wire.H_TIMING_GIVEN and bool(flags & wire.H_IDEAL) != self.ideal:
            problems.append(f"timing {'ideal' if flags & wire.H_IDEAL else 'bitrate'} asked, "
                            f"bus runs {'ideal' if self.ideal else 'bitrate'}")
        if problems:
            self._send(client, wire.REFUSE, payload="; ".join(problems).encode())
            self._flush_one(client)
            self._drop(client)
            return False
        client.greeted = True
        if not flags & wire.H_MONITOR:
            client.node, client.own = True, bool(flags & wire.H_OWN)
            self._nodes.append(client)
            self._exit_at = None
        self._send(client, wire.WELCOME, (wire.H_FD if self.fd else 0) |
                   (wire.H_IDEAL if self.ideal else 0) |
                   (wire.H_DIRECT if self._port is not None else 0), self.bitrate, self.data_bitrate,
                   self.started, wire.EPOCH.pack(self.epoch_offset))
        return True

    # -- the per-frame path -------------------------------------------------
    def _submit(self, client: _Client, aid: int, flags: int, dlc: int, data: bytes,
                sent: float, now: float) -> None:
        try:
            wire.check_frame(aid, flags, dlc, len(data), self.fd)
        except FrameError:
            self.errors["invalid_frames"] += 1
            return
        rec = (flags, dlc, aid, data)
        self.socket_frames += 1
        if self.ideal:
            # a socket node's frame goes into the direct nodes' order too
            t = now if self._port is None else self._port.send(flags, dlc, aid, data, None)
            self._count(rec, t, t)
            self._finish(client, rec, t, t)
            return
        client.pending += 1
        if self._port is not None:  # into the direct order; it comes back from the FIFO
            self._relayed.append(client)
            self._port.send(flags, dlc, aid, data, None)
        else:
            self._timeline.submit(rec, timeline.clamp(sent, now), client)
        if client.pending >= TX_QUEUE_LIMIT:
            client.paused = True  # its socket fills and its sends block, as a full TX FIFO

    def _advance(self, now: float) -> float | None:
        """Relaying in bitrate timing: run the timeline up to ``now``; when next to look.

        Every frame sent by ``now`` has reached this server (a send writes it
        to the socket before it returns, and this loop reads every socket first).
        """
        for got in self._timeline.advance(now):
            self._count(*got[1:])
            self._decided.append(got)
        decided = self._decided
        while decided and decided[0][3] <= now:
            self._finish(*decided.popleft())
        t = self._timeline.next_decision()
        eof = decided[0][3] if decided else None
        return min((x for x in (t, eof) if x is not None), default=None)

    def _count(self, rec: timeline.Record, sof: float, eof: float) -> None:
        """One frame decided: the counters and the load window."""
        flags, _dlc, aid, _data = rec
        dur = self._timeline.duration(rec)  # modelled bit time, in ideal timing too
        self.frames += 1
        self.busy += dur
        self.per_id[f"0x{aid:08X}" if flags & wire.EXT else f"0x{aid:03X}"] += 1
        recent = self._recent
        recent.append((eof - dur, eof))
        while recent[0][1] < eof - self.window:
            recent.popleft()

    def _finish(self, sender: Any, rec: timeline.Record, sof: float, eof: float) -> None:
        """One frame at its end of slot: to every node reading through its socket."""
        flags, dlc, aid, data = rec
        if sender is not None and not self.ideal:
            sender.pending -= 1
            if sender.paused and sender.pending < TX_QUEUE_LIMIT // 2:
                sender.paused = False
        rec_b = None  # packed only for a node that reads through its socket
        for c in self._nodes:
            if c.token:
                continue  # a direct node: the sender wrote to it
            if c is sender:
                if not c.own:
                    continue
                c.out += wire.HEADER.pack(wire.FRAME, flags | wire.OWN, dlc, len(data), aid,
                                          sof, eof) + data
                self.socket_frames += 1
            elif len(c.out) < OUT_LIMIT:
                if rec_b is None:
                    rec_b = wire.HEADER.pack(wire.FRAME, flags, dlc, len(data), aid, sof,
                                             eof) + data
                c.out += rec_b
                self.socket_frames += 1
            else:
                self.errors["rx_overruns"] += 1  # that node is not reading: it loses frames
                self._overruns[c.pid] += 1

    def stats(self, now: float) -> dict:
        """Counters and bus load (modelled bit time over wall time)."""
        lo = now - self.window
        recent = sum(min(e, now) - max(s, lo) for s, e in self._recent if e > lo and s < now)
        uptime = max(now - self.started, 1e-9)
        frames, overruns = self._port.counters() if self._port is not None else (self.frames, 0)
        self._look_at_overruns()
        return {"channel": self.channel, "bitrate": self.bitrate,
                "data_bitrate": self.data_bitrate, "fd": self.fd,
                "timing": "ideal" if self.ideal else "bitrate", "nodes": len(self._nodes),
                "delivery": "direct" if self._port is not None else "server",
                "uptime_s": uptime, "frames": frames, "busy_s": self.busy,
                "load_total": self.busy / uptime, "window_s": self.window,
                "load_window": recent / self.window,
                "pending": self._timeline.pending, "socket_frames": self.socket_frames,
                "errors": {"invalid_frames": self.errors["invalid_frames"],
                           "protocol_errors": self.errors["protocol_errors"],
                           "rx_overruns": self.errors["rx_overruns"] + overruns},
                "server_pid": os.getpid(),
                # node to node, a member stopped inside a send stops the bus: say who
                "lock_holder": (None if self._port is None
                                else lockholder.stuck_holder(direct.bus_file(self.channel))),
                "rx_overruns_by_pid": {str(pid): n for pid, n in sorted(self._overruns.items())
                                       if n},
                "per_id": dict(sorted(self.per_id.most_common(2000)))}


def _clear_stale_socket(channel: str, path: Path) -> None:
    """Remove the socket of a killed server of ``channel``; refuse anything else there."""
    try:
        wire.connect(channel, 1.0).close()
    except FileNotFoundError:
        return
    except ConnectionRefusedError:
        path.unlink()  # ours (connect checked the owner) and no one listens: stale
        return
    raise RigError(f"an embedded bus server already serves channel {channel!r} ({path})")


def _low_timer_slack() -> None:
    """Ask Linux for 1 ns timer slack (default 50 us) so wake-ups land on time."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(29, 1, 0, 0, 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        pass


LOW_NICE = 10  # the counting server's niceness (see _low_priority)


def _low_priority() -> None:
    """Direct delivery: the server only counts, so it yields to every normal process.

    Nice 10, not SCHED_IDLE: the loops are SCHED_FIFO, so nothing of the fair scheduler
    delays them, and an idle-class server got no CPU at all while another job kept the
    cores busy: its answers to ``rig bus stats`` took seconds, and its count overran.
    """
    try:
        os.nice(LOW_NICE)
    except (AttributeError, OSError):
        pass


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m rig.bus.embedded.server",
                                description="Serve one channel of the embedded CAN bus.")
    p.add_argument("--channel", default="rig0")
    p.add_argument("--bitrate", type=int, default=1_000_000)
    p.add_argument("--data-bitrate", type=int, default=None)
    p.add_argument("--fd", action="store_true")
    p.add_argument("--timing", choices=wire.TIMINGS, default="bitrate")
    p.add_argument("--auto", action="store_true",
                   help="exit --linger seconds after the last node leaves")
    p.add_argument("--linger", type=float, default=2.0)
    p.add_argument("--relay", action="store_true",
                   help="relay every frame instead of node-to-node delivery")
    p.add_argument("--ready-fd", type=int, default=None,
                   help="write 'ok' or the error to this fd once listening (starter holds the lock)")
    p.add_argument("--detach", action="store_true", help="fork into a new session first")
    return p


def run_server(server: BusServer, ready_fd: int | None = None) -> None:
    """Bind (under the channel lock unless a starter holds it) and serve until stopped."""
    def _stop(signum: int, _frame: object) -> None:
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, _stop)
    if hasattr(signal, "SIGUSR1"):  # `kill -USR1 PID`: every thread's stack to its log, and on
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    _low_timer_slack()
    try:
        if ready_fd is None:
            with wire.channel_lock(server.channel):
                server.bind()  # refuses a channel a live server serves
        else:
            server.bind()
    except BaseException as exc:
        if ready_fd is not None:
            os.write(ready_fd, f"error: {exc}\n".encode())
            os.close(ready_fd)
        raise
    if ready_fd is not None:
        os.write(ready_fd, b"ok\n")
        os.close(ready_fd)
    if server.direct:
        _low_priority()
    try:
        server.serve()
    finally:
        server.close()


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.detach:
        if os.fork():
            os._exit(0)  # the starter reaps this at once; the server lives on, unparented
        os.setsid()
    try:
        try:
            server = BusServer(args.channel, bitrate=args.bitrate,
                               data_bitrate=args.data_bitrate, fd=args.fd, timing=args.timing,
                               auto_exit=args.auto, linger=args.linger,
                               direct_delivery=not args.relay)
        except RigError as exc:
            if args.ready_fd is not None:
                os.write(args.ready_fd, f"error: {exc}\n".encode())
            raise
        run_server(server, args.ready_fd)
    except KeyboardInterrupt:
        return 0
    except (RigError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
