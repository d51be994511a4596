"""The embedded bus as a python-can interface: ``can.Bus(interface="hilrig", channel="rig0")``.

Received messages are :class:`EmbeddedMessage`: ``timestamp`` is the end of
the frame's bus slot (its EOF plus the 3-bit intermission, when the bus is
free again) and ``sof_timestamp`` its start of frame, both seconds since the
epoch as python-can defines them (and SocketCAN stamps them).  The bus itself
runs on CLOCK_MONOTONIC, shared by every process on the host; its server
reads the offset to the epoch once (:func:`messages.epoch_offset`) and hands it
to every node, so all nodes stamp a frame with the same float, and
differences of timestamps are the model's, to the 0.24 us resolution of a
float of epoch seconds: ``timestamp - sof_timestamp`` is the frame's
``bitlen.message_bits(msg).duration_s(bitrate, data_bitrate)`` in
``bitrate`` timing and 0 in ``ideal`` timing.  Compare timestamps with
``time.time()``, never with ``time.monotonic()``.

Options python-can's tools pass to every interface (``single_handle`` from
``python -m can.logger`` and the other ``can.cli`` tools, bit-timing keys
from a config file, ...) are accepted and ignored (logged at debug level); a
misspelled option of this bus is refused, with the nearest known one.

Errors are python-can's: :class:`~rig.errors.BusOpenError` (a
``can.CanInitializationError``) when the bus cannot be opened,
:class:`~rig.errors.BusDeadError` (a ``can.CanOperationError``) for a send or
receive on a bus that went away.

``send`` writes the frame straight to every other node
(:mod:`rig.bus.embedded.direct`) and returns once all have it (checked; in
``bitrate`` timing in arbitration, not yet on the wire).  In ``bitrate``
timing every node runs the bus timeline on the frames it reads
(:mod:`rig.bus.embedded.timeline`) and hands each out at its end of frame;
``send`` waits, up to ``timeout``, only while this node already has 256
frames waiting (a full TX FIFO; its own frames counted as if alone on the
bus).  On a server that relays (``rig bus serve --relay``) frames go
through the server's socket instead, with the same timing.
"""

from __future__ import annotations

import difflib
import json
import logging
import os
import select
import socket
import threading
import time
from collections import deque
from typing import Any

import can

from rig.bus.embedded import connect, direct, messages, timeline, wire
from rig.bus.embedded.messages import EmbeddedMessage
from rig.errors import BusDeadError, BusError, BusOpenError, ConfigError, FrameError

_HSIZE = wire.HEADER.size
_RECV_LOG = logging.getLogger("can.bus")  # where BusABC.recv logs each received frame
_HEADER_UNPACK = wire.HEADER.unpack_from
_TIME_LIMIT, _MAX_FRAME_S = messages.TIME_LIMIT, messages.MAX_FRAME_S
DEFAULT_CHANNEL = "rig0"
DEFAULT_BITRATE = 1_000_000
_LOG = logging.getLogger(__name__)
_OPTIONS = ("bitrate", "data_bitrate", "fd", "timing", "receive_own_messages", "can_filters",
            "linger", "start_server", "connect_timeout")
# What python-can passes to any interface, whatever it takes: can.cli's
# create_bus_from_namespace adds single_handle (can.logger, can.player,
# can.viewer, can.bridge, cantools monitor); --bus-kwargs' own example is
# app_name and serial; can.util.load_config turns a config file's state into a
# can.BusState and leaves its bit-timing keys beside the timing it builds.
PYTHON_CAN_GENERIC = frozenset(
    {"single_handle", "app_name", "serial", "state", "poll_interval"}
    | set(can.typechecking.BitTimingDict.__annotations__)
    | set(can.typechecking.BitTimingFdDict.__annotations__))


class EmbeddedBus(can.BusABC):
    """A node on the embedded bus (python-can interface ``hilrig``).

    Args:
        channel: the bus's name (default ``rig0``); one server per channel.
        can_filters: as python-can defines them (applied in this process).
        bitrate: arbitration bitrate; None takes the running bus's (1 Mbit/s if new).
        data_bitrate: CAN FD data-phase bitrate (default: the bitrate).
        fd: a CAN FD bus; None takes the running bus's (classic if new).
        timing: ``"bitrate"`` (frames hold the bus for their bit time) or
            ``"ideal"`` (delivered at once); or a ``can.BitTiming`` /
            ``can.BitTimingFd`` giving the bitrates.
        receive_own_messages: also receive the frames this node sends.
        linger: seconds an auto-started server outlives its last node.
        start_server: start a server if none runs (else :class:`BusOpenError`).
        connect_timeout: seconds to wait for the server.

    Other keywords: those in :data:`PYTHON_CAN_GENERIC` are ignored; any other
    raises :class:`ConfigError` naming the nearest known one.
    """

    # frames this node's receive queue holds unread before it overruns: its FIFO, the smallest
    # of its queues (a reader that batches, as the recorder, sizes its batches by it)
    receive_queue_frames = direct.QUEUE_FRAMES

    def __init__(self, channel: Any = DEFAULT_CHANNEL, can_filters: Any = None, *,
                 bitrate: int | None = None, data_bitrate: int | None = None,
                 fd: bool | None = None, timing: Any = None,
                 receive_own_messages: bool = False, linger: float = 2.0,
                 start_server: bool = True, connect_timeout: float = 15.0,
                 **others: Any) -> None:
        _check_others(others)
        self.channel = wire.check_channel(DEFAULT_CHANNEL if channel is None else channel)
        if isinstance(timing, can.BitTimingFd):
            bitrate, data_bitrate, fd = timing.nom_bitrate, timing.data_bitrate, True
            timing = None
        elif isinstance(timing, can.BitTiming):
            bitrate, timing = timing.bitrate, None
        elif timing is not None and timing not in wire.TIMINGS:
            raise ConfigError(f"timing {timing!r} is not one of {', '.join(wire.TIMINGS)}")
        bitrate = None if bitrate is None else wire.check_bitrate(bitrate)
        data_bitrate = None if data_bitrate is None else \
            wire.check_bitrate(data_bitrate, "data bitrate")
        if data_bitrate and fd is False:
            raise ConfigError(f"data bitrate {data_bitrate} needs a CAN FD bus (fd=True)")
        self._send_lock = threading.Lock()
        self._rx: deque[EmbeddedMessage] = deque()
        self._buf = bytearray()
        self._fbuf = bytearray()  # the direct FIFO's partial record
        self._own = bool(receive_own_messages)
        self._direct = None
        self._view: timeline.View | None = None  # bitrate timing, direct: this node's timeline
        self._accept: Acceptance | None = None  # python-can's filters (see _apply_filters)
        self._timed: Any = None  # bitrate timing, direct, C: the timeline and its wait (_fast.Timed)
        self._duration: Any = None  # bitrate timing: a frame's slot, timeline.Timeline.duration
        self._txq: Any = None  # bitrate timing: its TX FIFO's queue (the C sender's, if built)
        self._sender = self._receiver = None  # the C path's, in ideal timing
        self._offset = messages.epoch_offset()  # until the server says the bus's (WELCOME)
        self._min_time = max(0.0, time.monotonic() - messages.JOIN_SLACK_S)
        self._frames = None
        self._skipping, self._bad = False, 0  # the Python parser's (split_frames)
        try:
            self._sock = self._connect(bitrate, data_bitrate, fd, timing, linger, start_server,
                                       connect_timeout)
            self._frames = messages.c_parser(self._offset, self._min_time)
            if self._offered_direct:
                self._join_direct()
        except BusOpenError:
            raise
        except (BusError, OSError) as exc:  # python-can's: CanInitializationError
            raise BusOpenError(str(exc) if isinstance(exc, BusError) else
                               f"embedded bus channel {self.channel!r}: cannot open: "
                               f"{exc}") from exc
        if self._direct is not None:
            self._direct_fds = (self._direct.fileno(), self._sock.fileno())
            fast = self._direct.fast
            if fast is not None and self._frames is not None and not self._direct.timed:
                self._receiver = fast.Receiver(*self._direct_fds, self._frames, self.channel)
            self._sender = self._direct.sender(self._own, self._frames, self.bitrate)
            if self._direct.timed:
                self._txq = (timeline.TxQueue() if self._sender is None else self._sender).queue
        self._sock.settimeout(0.0)  # sends and receives try first, then select()
        self._can_protocol = can.CanProtocol.CAN_FD if self.fd else can.CanProtocol.CAN_20
        self.channel_info = (f"hilrig embedded bus {self.channel!r} ({self.bitrate} bit/s"
                             f"{f', FD data {self.data_bitrate} bit/s' if self.fd else ''}, "
                             f"{self.timing} timing)")
        super().__init__(self.channel, can_filters)

    def _connect(self, bitrate: int | None, data_bitrate: int | None, fd: bool | None,
                 timing: str | None, linger: float, start_server: bool,
                 timeout: float) -> socket.socket:
        ch = self.channel
        for _ in range(3):  # a server may be closing just as we connect: try again
            try:
                sock = wire.connect(ch, timeout)
            except (OSError, ValueError):
                if not start_server:
                    raise BusOpenError(f"no embedded bus server serves channel {ch!r} "
                                   f"(start one: rig bus serve --channel {ch})") from None
                with wire.channel_lock(ch):
                    try:
                        sock = wire.connect(ch, timeout)
                    except (OSError, ValueError):
                        connect.start_server(ch, bitrate or DEFAULT_BITRATE, data_bitrate, bool(fd),
                                      timing or "bitrate", linger, timeout)
                        try:
                            sock = wire.connect(ch, timeout)
                        except (OSError, ValueError) as exc:
                            raise BusOpenError(f"embedded bus server for channel {ch!r} started "
                                           f"but cannot be reached: {exc}") from exc
            try:
                self.fd, self.timing, self.bitrate, self.data_bitrate, \
                    self._offered_direct, offset = connect.hello(
                        sock, self._buf, ch, bitrate=bitrate, data_bitrate=data_bitrate, fd=fd,
                        timing=timing, own=self._own, monitor=False)
                if offset is not None:
                    self._offset = offset
                return sock
            except (ConnectionError, BrokenPipeError):
                sock.close()
                self._buf.clear()
            except BaseException:
                sock.close()
                raise
        raise BusOpenError(f"embedded bus channel {ch!r}: the server kept closing connections; "
                       f"see {wire.runtime_dir() / (ch + '.log')}")

    def _join_direct(self) -> None:
        from rig.bus.embedded.direct import DirectPort  # POSIX only
        try:
            self._direct = DirectPort(self.channel, timed=self.timing != "ideal")
            if self._direct.timed:
                line = timeline.Timeline(self.bitrate, self.data_bitrate)
                self._duration = line.duration
                fast = self._direct.fast
                if fast is not None and self._frames is not None and hasattr(fast, "Timed"):
                    self._timed = fast.Timed(self._direct.fileno(), self._sock.fileno(),
                                             *self._direct.sync_args(), self._frames,
                                             self.channel, self.bitrate, line.duration,
                                             self._min_time, self._own)
                else:
                    self._view = timeline.View(line, self._direct.sync, self._min_time,
                                               keep_own=self._own)
                self._apply_filters(None)
            self._sock.sendall(wire.HEADER.pack(wire.JOIN, 0, 0, 8, 0, 0.0, 0.0)
                               + self._direct.token.to_bytes(8, "little"))
        except BaseException:
            if self._direct is not None:
                self._direct.close()
            self._sock.close()
            raise

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Hand ``msg`` to the bus; :class:`FrameError` if it is not a valid frame."""
        if self._direct is not None:  # straight into the other nodes' FIFOs
            with self._send_lock:
                try:
                    got = False if self._sender is None else self._sender(msg)
                    while isinstance(got, float):  # bitrate timing: its TX FIFO is full
                        self._tx_full(msg, got, timeout)
                        got = self._sender(msg)  # type: ignore[misc]
                    if got is False:  # not a plain classic frame, or no C path: Python
                        flags, dlc, aid, data = self._frame_of(msg)
                        if self._txq is not None:
                            self._tx_wait(msg, (flags, dlc, aid, data), timeout)
                        self._direct.send(flags, dlc, aid, data, timeout, self._own)
                    elif got is not True:  # some members' writes failed; C holds the lock
                        self._direct.finish(got, 0, msg.dlc, msg.arbitration_id,
                                            bytes(msg.data), timeout, self._own)
                except FrameError:
                    raise
                except (OSError, ValueError) as exc:
                    raise BusDeadError(f"embedded bus channel {self.channel!r}: send failed: "
                                       f"{exc}") from exc
            return
        flags, dlc, aid, data = self._frame_of(msg)
        rec = wire.HEADER.pack(wire.FRAME, flags, dlc, len(data), aid, time.monotonic(),
                               0.0) + data
        with self._send_lock:
            view = memoryview(rec)
            deadline = None if timeout is None else time.monotonic() + timeout
            while view:
                try:
                    view = view[self._sock.send(view):]
                    continue
                except BlockingIOError:
                    pass
                except OSError as exc:
                    raise BusDeadError(f"embedded bus channel {self.channel!r}: send failed: "
                                       f"{exc}") from exc
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0 or \
                        not select.select([], [self._sock], [], left)[1]:
                    raise can.CanOperationError(
                        f"send of frame 0x{msg.arbitration_id:X} timed out after {timeout} s "
                        f"(the bus is saturated)")

    def _tx_wait(self, msg: can.Message, rec: timeline.Record, timeout: float | None) -> None:
        """Bitrate timing, direct: the frame joins this node's TX FIFO (:class:`timeline.TxQueue`).

        :data:`timeline.TX_QUEUE_LIMIT` frames waiting by its count: the
        send waits (sleeps) until one would be done, or raises
        ``can.CanOperationError`` if ``timeout`` ends first.
        """
        slot = self._duration(rec)
        while (free := self._txq(time.monotonic(), slot)) is not None:
            self._tx_full(msg, free, timeout)

    @staticmethod
    def _tx_full(msg: can.Message, free: float, timeout: float | None) -> None:
        """The TX FIFO is full until ``free``: sleep to then, or raise if ``timeout`` ends first."""
        left = free - time.monotonic()
        if timeout is not None and left > timeout:
            raise can.CanOperationError(
                f"send of frame 0x{msg.arbitration_id:X} timed out after {timeout} s "
                f"(the bus is saturated)")
        time.sleep(max(0.0, left))

    def _frame_of(self, msg: can.Message) -> tuple[int, int, int, bytes]:
        """(flags, dlc, arbitration_id, data) of ``msg``; :class:`FrameError` if invalid."""
        flags = (wire.EXT if msg.is_extended_id else 0) | (wire.RTR if msg.is_remote_frame else 0) \
            | (wire.FD if msg.is_fd else 0) | (wire.BRS if msg.bitrate_switch else 0) \
            | (wire.ESI if msg.error_state_indicator else 0)
        data = bytes(msg.data) if msg.data else b""
        if msg.is_error_frame:
            raise FrameError(f"frame 0x{msg.arbitration_id:X}: error frames cannot be sent",
                             msg.arbitration_id)
        aid, dlc = msg.arbitration_id, msg.dlc
        wire.check_frame(aid, flags, dlc, len(data), self.fd)
        return flags, dlc, aid, data

    def _apply_filters(self, filters: Any) -> None:
        """python-can's filters; in bitrate timing this node's timeline applies them too, so
        it never wakes for a frame it filters out (as a controller's acceptance filter)."""
        self._accept = accept = Acceptance(filters) if filters else None
        if self._view is not None:
            self._view.set_filter(accept)
        if self._timed is not None:
            self._timed.set_filter(None if accept is None else accept.map, accept)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """python-can's ``recv``, straight from this bus (the 1 ms path).

        With filters, the frames they refuse are passed over within the one call, so
        ``recv(timeout=0)`` returns the first frame taken that waits (python-can's
        ``BusABC.recv`` would return None when the first one waiting is refused); in
        bitrate timing this node's timeline never hands them out at all.
        """
        if _RECV_LOG.isEnabledFor(self.RECV_LOGGING_LEVEL):
            return super().recv(timeout)  # python-can's receive log (and its filtering)
        accept = self._accept
        if accept is None or self._view is not None or self._timed is not None:
            return self._recv_one(timeout)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            msg = self._recv_one(None if deadline is None else max(0.0, deadline - time.monotonic()))
            if msg is None or accept(msg.arbitration_id, wire.EXT if msg.is_extended_id else 0):
                return msg

    def _recv_one(self, timeout: float | None) -> can.Message | None:
        rx = self._rx
        if self._receiver is not None and not rx:  # ideal timing, the C path: most calls end here
            got = self._receive_c(timeout)
            if got is None:
                return None
            if got is not False:
                rx.extend(got)
                return rx.popleft()
            # False: the server's socket spoke, which it does only when it goes away
        return self._recv_internal(timeout)[0]

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        rx = self._rx
        if rx:
            return rx.popleft(), False
        if self._timed is not None:
            return self._recv_timed_c(timeout), False
        deadline = None if timeout is None else time.monotonic() + timeout
        if self._view is not None:
            return self._recv_timed(deadline)
        if self._direct is not None:
            return self._recv_direct(deadline)
        while True:
            try:
                data = self._sock.recv(1 << 16)
            except BlockingIOError:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0 or \
                        not select.select([self._sock], [], [], left)[0]:
                    return None, False
                continue
            except OSError as exc:
                raise BusDeadError(f"embedded bus channel {self.channel!r}: {exc}") from exc
            if not data:
                raise wire.server_gone(self.channel, self._sock)
            self._parse(self._buf, data)
            if rx:
                return rx.popleft(), False

    def _receive_c(self, timeout: float | None) -> list | None | bool:
        """One wait of the C receiver: messages (some), None (timed out), False (the socket spoke)."""
        try:
            return self._receiver(timeout)  # type: ignore[misc]
        except OSError as exc:
            raise BusDeadError(f"embedded bus channel {self.channel!r}: {exc}") from exc

    def _recv_direct(self, deadline: float | None) -> tuple[can.Message | None, bool]:
        rx, fds, receive = self._rx, self._direct_fds, self._receiver
        fifo, sock = fds
        while True:
            left = None if deadline is None else deadline - time.monotonic()
            if receive is not None:  # the C path: wait, read, parse in one call
                got = self._receive_c(left)
                if got is None:
                    return None, False
                if got is not False:
                    rx.extend(got)
                    return rx.popleft(), False
                readable = True
            else:
                ready = select.select(fds, (), (), None if left is None else max(0.0, left))[0]
                if not ready:
                    if left is not None and deadline - time.monotonic() <= 0:
                        return None, False
                    continue
                if fifo in ready:  # select first: no read in vain
                    try:
                        data = os.read(fifo, 1 << 16)  # more waits for the next call
                    except BlockingIOError:
                        data = b""
                    except OSError as exc:
                        raise BusDeadError(f"embedded bus channel {self.channel!r}: {exc}") \
                            from exc
                    if data:
                        self._parse(self._fbuf, data)
                    if rx:
                        return rx.popleft(), False
                readable = sock in ready
            if readable:
                self._check_server()

    def _recv_timed_c(self, timeout: float | None) -> can.Message | None:
        """Bitrate timing, direct, in C: ``_fast.Timed`` runs this node's timeline and waits."""
        timed, rx = self._timed, self._rx
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            bad = timed.bad
            try:
                got = timed(None if deadline is None else max(0.0, deadline - time.monotonic()))
            except OSError as exc:
                raise BusDeadError(f"embedded bus channel {self.channel!r}: {exc}") from exc
            finally:
                if timed.bad != bad:
                    self._count_bad(timed.bad - bad)
            if got is None:
                return None
            if got is not False:
                rx.extend(got)
                return rx.popleft()
            self._check_server()

    def _recv_timed(self, deadline: float | None) -> tuple[can.Message | None, bool]:
        """Bitrate timing, direct: run this node's timeline; hand each frame out at its eof."""
        rx, view, fds = self._rx, self._view, self._direct_fds
        assert view is not None
        fifo = fds[0]
        channel, offset, first = self.channel, self._offset, True
        while True:
            now = time.monotonic()
            if view.need_sync(now):  # the bus fell idle with frames waiting: who else sent?
                self._count_bad(view.sync())
            for tag, (flags, dlc, aid, data), sof, eof in view.due(now):
                rx.append(messages.from_record(channel, flags | tag, dlc, aid, sof + offset,
                                               eof + offset, data))
            if rx:
                return rx.popleft(), False
            left = None if deadline is None else deadline - now
            if left is not None and left <= 0 and not first:
                return None, False
            first = False
            wake = view.wake()
            waits = [x for x in (left, None if wake is None else wake - now) if x is not None]
            wait = max(0.0, min(waits)) if waits else None
            # a frame decided ends first whatever comes meanwhile: sleep to its eof unwoken
            watch = not (view.decided and wait is not None and wait > 0)
            ready = select.select(fds if watch else (), (), (), wait)[0]
            if fifo in ready:
                try:
                    self._count_bad(view.feed(self._direct.drain()))  # type: ignore[union-attr]
                except OSError as exc:
                    raise BusDeadError(f"embedded bus channel {channel!r}: {exc}") from exc
            if len(ready) > (fifo in ready):
                self._check_server()

    def _count_bad(self, bad: int) -> None:
        if bad:
            _LOG.warning("embedded bus channel %r: %d bad record(s) skipped (%d in all)",
                         self.channel, bad, self.bad_records)

    def _check_server(self) -> None:
        """The socket of a direct node spoke: the server speaks only to say it went away."""
        try:
            gone = not self._sock.recv(1 << 16)
        except BlockingIOError:
            gone = False
        except OSError:
            gone = True
        if gone:
            raise wire.server_gone(self.channel, self._sock)

    def _parse(self, buf: bytearray, data: bytes) -> None:
        frames = self._frames
        if frames is not None:  # the C parser: checked records to messages in one call
            if buf:  # the rest of a record cut by the last read
                buf += data
                msgs, used = frames(self.channel, buf)
                del buf[:used]
            else:
                msgs, used = frames(self.channel, data)
                if used < len(data):
                    buf += data[used:]
            self._rx.extend(msgs)
            return
        offset, min_time = self._offset, self._min_time
        if not buf and len(data) >= _HSIZE and not self._skipping:  # the common case:
            kind, flags, dlc, length, aid, sof, eof = _HEADER_UNPACK(data)  # one plain frame
            if len(data) == _HSIZE + length and kind == wire.FRAME and not flags \
                    and aid <= 0x7FF and dlc == length <= 8 and eof < _TIME_LIMIT \
                    and min_time <= sof <= eof <= sof + _MAX_FRAME_S:  # messages.frame_ok's
                self._rx.append(messages.from_record(self.channel, 0, dlc, aid, sof + offset,
                                                     eof + offset, data[_HSIZE:]))
                return
        if buf:  # the rest of a record cut by the last read
            buf += data
            records, used, bad, self._skipping = messages.split_frames(buf, self._skipping,
                                                                       min_time)
            del buf[:used]
        else:
            records, used, bad, self._skipping = messages.split_frames(data, self._skipping,
                                                                       min_time)
            if used < len(data):
                buf += data[used:]
        if bad:
            self._bad += bad
            _LOG.warning("embedded bus channel %r: %d bad record(s) skipped (%d in all)",
                         self.channel, bad, self._bad)
        channel, append = self.channel, self._rx.append
        for flags, dlc, aid, sof, eof, payload in records:
            append(messages.from_record(channel, flags, dlc, aid, sof + offset, eof + offset,
                                        payload))

    @property
    def bad_records(self) -> int:
        """Runs of bytes received that were no valid frame record, skipped."""
        if self._view is not None:
            return self._view.bad
        if self._timed is not None:
            return self._timed.bad
        return self._frames.bad_records if self._frames is not None else self._bad

    @property
    def epoch_offset(self) -> float:
        """``time.time() - time.monotonic()`` as the bus's server read it when it started."""
        return self._offset

    def stats(self) -> dict:
        """The bus's counters and load (see :func:`stats`)."""
        return stats(self.channel)

    def shutdown(self) -> None:
        if not self._is_shutdown:
            if self._timed is not None:
                self._timed.close()  # it holds the bus map: release it before the map closes
            if self._direct is not None:
                self._direct.close()
            self._sock.close()
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> list[dict]:
        try:
            names = sorted(p.stem for p in wire.runtime_dir().glob("*.sock"))
        except BusError:
            return []
        return [{"interface": "hilrig", "channel": name} for name in names]


class Acceptance:
    """python-can's filter list as (arbitration_id, flags) -> bool (BusABC._matches_filters'), the
    standard IDs' answers in a bitmap, which ``map`` hands to the C timeline (_fast.Timed)."""

    def __init__(self, filters: Any) -> None:
        self._rules = [(int(f["can_id"]), int(f["can_mask"]), f.get("extended")) for f in filters]
        bits = bytearray(257)
        for aid in range(0x800):
            if self._match(aid, False):
                bits[aid >> 3] |= 1 << (aid & 7)
        bits[256] = 1  # any extended ID wakes; __call__ decides
        self.map = bytes(bits)

    def _match(self, aid: int, ext: bool) -> bool:
        return any((rule is None or rule == ext) and not (aid ^ can_id) & mask
                   for can_id, mask, rule in self._rules)

    def __call__(self, aid: int, flags: int) -> bool:
        if flags & wire.EXT:
            return self._match(aid, True)
        return aid <= 0x7FF and bool(self.map[aid >> 3] >> (aid & 7) & 1)


def _check_others(others: dict[str, Any]) -> None:
    """Ignore python-can's generic keywords; refuse any other (a typo must not pass)."""
    ignored = sorted(set(others) & PYTHON_CAN_GENERIC)
    if ignored:
        _LOG.debug("embedded bus: ignoring python-can option(s) %s", ", ".join(ignored))
    unknown = sorted(set(others) - PYTHON_CAN_GENERIC)
    if unknown:
        hints = []
        for name in unknown:
            near = difflib.get_close_matches(name, _OPTIONS, n=1)
            hints.append(f"{name} (did you mean {near[0]}?)" if near else name)
        raise ConfigError(f"unknown option(s) for the embedded bus: {', '.join(hints)}; "
                          f"known: {', '.join(_OPTIONS)}")


def stats(channel: Any = DEFAULT_CHANNEL, timeout: float = 5.0) -> dict:
    """Counters and bus load of a running channel, from any process.

    Keys: ``frames``, ``per_id`` (``"0x181"``; 8 hex digits: extended),
    ``load_window`` (busy fraction over the last ``window_s``), ``load_total``
    (since the server started, ``uptime_s``), ``busy_s``, ``errors``
    (``invalid_frames``, ``protocol_errors``, ``rx_overruns``), ``nodes``,
    ``pending`` and the bus settings.  Load counts modelled bit time.
    """
    ch = wire.check_channel(channel)
    try:
        sock = wire.connect(ch, timeout)
    except (OSError, ValueError):
        raise BusOpenError(f"no embedded bus server serves channel {ch!r} (nothing has it open; "
                       f"start one: rig bus serve --channel {ch})") from None
    with sock:
        buf = bytearray()
        try:
            connect.hello(sock, buf, ch, bitrate=None, data_bitrate=None, fd=None, timing=None,
                   own=False, monitor=True)
            sock.sendall(wire.HEADER.pack(wire.STATS, 0, 0, 0, 0, 0.0, 0.0))
            reply = connect.recv_record(sock, buf, f"stats of channel {ch!r}")
        except OSError as exc:
            raise BusError(f"embedded bus channel {ch!r}: stats failed: {exc}") from exc
    return json.loads(reply[-1])
