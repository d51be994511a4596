"""The passive recorder node: like candump, it records every frame it sees and never sends.

It sleeps in ``bus.recv(timeout)``; the timeout is the time to the next due
flush or statistics window, so an idle recorder wakes ~10 times a second.  A
busy one takes every frame waiting, then sleeps while the bus's receive queue fills
(:func:`batch_seconds`: 100 ms where the queue holds four times that of a full bus, less where
it does not): it wakes ~10 times a second, not once per frame, and leaves the CPU to the loop
it watches.  Each wake-up starts on caches the loops have filled: a frame costs the recorder
x0.71 the CPU in 100 ms batches that it does in 10 ms ones (docs/benchmarks.md).  Rig events
arrive as JSON lines (from the process that started it, on its stdin) through a reader thread
that blocks in ``readline``.

On SocketCAN the kernel's socket queue is the recorder's only buffer: while the loop writes or
flushes a chunk (or the machine does not schedule it), frames wait there, and what does not fit
is dropped.  The recorder deepens it and counts the kernel's drops (``kernel_drops``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import queue
import threading
import time
from dataclasses import dataclass
from typing import IO, Any, Callable, Iterable, Mapping, NoReturn

import can

from rig.bus.bitlen import frame_bits
from rig.errors import BusError, RecordingError
from rig.recording import kernelq
from rig.recording.signals import SignalDecoders, parse_devices
from rig.recording.timing import PassiveTiming
from rig.recording.writer import FLUSH_INTERVAL_NS, Compression, McapRecorder

MAX_BATCH = 20_000  # frames taken in one go before the loop looks at flushes and events
STOP_KIND = "stop"  # an event of this kind ends the recording after it is written
# SocketCAN's receive queue: ~40,000 classic frames at 768 bytes of kernel memory each (the kernel
# doubles the request), 4 s of a full 1 Mbit/s bus; memory is used only while frames wait
KERNEL_QUEUE_BYTES = 16 << 20
BATCH_S = FLUSH_INTERVAL_NS / 1e9  # the longest sleep between batches: the flush interval
SHORT_BATCH_S = 0.01  # a bus that does not say how deep its receive queue is
QUEUE_MARGIN = 4  # a batch fills at most a quarter of the receive queue, on a full bus


@dataclass(frozen=True)
class RecordSummary:
    """What a recording run saw and wrote."""

    path: str
    frames_seen: int
    frames_written: int
    decoded: int
    decode_errors: int
    events: int
    seconds: float
    timing: tuple[dict[str, Any], ...] = ()  # the per-run /rig/timing rows (bus-wide, per device)
    kernel_drops: int | None = None  # frames the kernel dropped unread (None: no socket to ask)


def e2e_checker(decoders: SignalDecoders) -> Callable[[int, bytes], tuple[bool, int]] | None:
    """``(frame_id, data) -> (ok, lost)`` from ``rig.protocol.E2EReceiver``, if it exists.

    An error is a repeated, out-of-sequence or corrupted frame; ``lost`` counts
    the frames a counter jump skipped.
    """
    try:
        from rig.protocol import E2EReceiver, E2EStatus
    except ImportError:
        return None
    rx = E2EReceiver()
    fine = (E2EStatus.INITIAL, E2EStatus.OK)

    def check(frame_id: int, data: bytes) -> tuple[bool, int]:
        result = rx.check(frame_id, data)
        return result.status in fine, result.lost

    return check if decoders.by_id else None


def batch_seconds(bus: can.BusABC, queue: kernelq.QueueInfo | None, bitrate: float,
                  longest_s: float = BATCH_S) -> float:
    """The recorder's sleep between batches of frames: ``longest_s`` (the flush interval: a batch
    never holds frames longer than the writer would), or less where the bus's
    receive queue (a SocketCAN socket's buffer, the embedded bus's FIFO) would hold fewer than
    :data:`QUEUE_MARGIN` batches of a bus full of the shortest frames; :data:`SHORT_BATCH_S`
    for a bus that does not say."""
    frames = queue.frames if queue is not None else getattr(bus, "receive_queue_frames", None)
    if not frames:
        return SHORT_BATCH_S
    fastest = bitrate / frame_bits(0, b"").total  # frames a second
    return min(longest_s, frames / fastest / QUEUE_MARGIN)


def _read_events(stream: IO[str], out: "queue.SimpleQueue[dict[str, Any] | None]") -> None:
    for line in iter(stream.readline, ""):
        line = line.strip()
        if not line:
            continue
        try:
            event = json.loads(line)
            if not isinstance(event, dict):
                raise ValueError("not a JSON object")
        except ValueError as exc:
            event = {"kind": "bad-event", "source": "recorder",
                     "text": f"unreadable event line {line[:200]!r}: {exc}"}
        out.put(event)
    out.put(None)  # end of the stream


def _write_event(rec: McapRecorder, event: Mapping[str, Any]) -> None:
    detail = event.get("detail")
    rec.write_event(str(event.get("kind", "event")), str(event.get("text", "")),
                    source=str(event.get("source", "")),
                    detail=detail if isinstance(detail, Mapping) else {"value": detail},
                    time_ns=event.get("time_ns"))


def record(bus: can.BusABC, path: str | os.PathLike, *,
           devices: str | Iterable[str] | Mapping[str, int] | None = None,
           stop_event: threading.Event | None = None, duration: float | None = None,
           events_in: IO[str] | None = None, decoders: SignalDecoders | None = None,
           bitrate: float = 1_000_000, data_bitrate: float | None = None,
           window_s: float = 1.0, compression: Compression = Compression.ZSTD,
           flush_interval_ns: int = FLUSH_INTERVAL_NS, settings: Mapping[str, Any] | None = None,
           on_window: Callable[[RecordSummary], None] | None = None,
           batch_s: float | None = None) -> RecordSummary:
    """Record every frame on ``bus`` to ``path`` until stopped.

    Args:
        bus: any python-can bus; only ``recv`` is called.
        path: the ``.mcap`` file to write.
        devices: devices (and node IDs) whose frames are decoded, see
            :func:`parse_devices`; ignored when ``decoders`` is given.
        stop_event: set it to stop; ``duration``: stop after so many seconds.
        events_in: JSON lines ``{"kind", "text", "source", "detail", "time_ns"}``,
            written to ``/rig/events``; a ``"stop"`` event ends the recording.
        bitrate, data_bitrate: for the bus load statistics.
        window_s: period of the ``/rig/timing`` window statistics.
        settings: written as MCAP metadata and as the ``start`` event's detail.
        on_window: called after each statistics window (for progress display).
        batch_s: sleep between batches of frames (0: wake for each frame; None:
            :func:`batch_seconds`); the bus's receive queue must hold this long's frames (the
            embedded bus: its FIFO, ~30,000 frames; SocketCAN: its socket buffer, deepened to
            ``KERNEL_QUEUE_BYTES`` where the kernel allows).
    """
    if decoders is None:
        decoders = SignalDecoders.for_devices(parse_devices(devices))
    timing = PassiveTiming(decoders.ids("sensors"), decoders.ids("command"), bitrate=bitrate,
                           data_bitrate=data_bitrate, e2e_check=e2e_checker(decoders))
    events: queue.SimpleQueue[dict[str, Any] | None] = queue.SimpleQueue()
    if events_in is not None:
        threading.Thread(target=_read_events, args=(events_in, events), daemon=True,
                         name="recorder-events").start()
    stop = stop_event or threading.Event()
    t0 = time.monotonic()
    deadline = None if duration is None else time.monotonic_ns() + int(duration * 1e9)
    window_ns = int(window_s * 1e9)
    next_window = time.monotonic_ns() + window_ns
    seen = 0
    meta = {k: json.dumps(v, default=str) for k, v in (settings or {}).items()}
    rec = McapRecorder(path, decoders=decoders, compression=compression,
                       flush_interval_ns=flush_interval_ns, metadata=meta)
    kernelq.deepen(bus, KERNEL_QUEUE_BYTES)
    queue0 = kernelq.read(bus)
    if batch_s is None:
        batch_s = batch_seconds(bus, queue0, bitrate, flush_interval_ns / 1e9)

    def kernel_drops() -> int | None:  # since the recording began, not since the bus opened
        now = kernelq.read(bus)
        return None if now is None or queue0 is None else now.drops - queue0.drops

    def summary() -> RecordSummary:
        return RecordSummary(rec.path, seen, rec.frames, rec.decoded, rec.decode_errors,
                             rec.events, time.monotonic() - t0, kernel_drops=kernel_drops())

    def take(msg: can.Message | None, until: float | None = None) -> int:
        """Write ``msg`` and every frame waiting after it (up to ``MAX_BATCH``, or to the first
        one stamped after ``until``, which is dropped: it came after the stop); how many."""
        nonlocal seen
        got = 0
        while msg is not None and (until is None or msg.timestamp <= until):
            got += 1
            rec.write_frame(msg)
            timing.observe(rec.last_timestamp_ns, msg.arbitration_id, bytes(msg.data),
                           dlc=msg.dlc, extended=msg.is_extended_id,
                           remote=msg.is_remote_frame, fd=msg.is_fd, brs=msg.bitrate_switch)
            msg = bus.recv(timeout=0.0) if got < MAX_BATCH else None
        seen += got
        return got

    def receive_failed(exc: can.CanError) -> NoReturn:
        rec.write_event("fault", f"bus receive failed: {exc}", source="recorder")
        raise BusError(f"recorder: receiving from the bus failed: {exc}") from exc

    def write_window() -> None:
        end = timing.last_ns if timing.last_ns is not None else time.time_ns()
        for row in timing.window(end):
            rec.write_timing(row, time_ns=end)
        if on_window is not None:
            on_window(summary())

    with rec:
        rec.write_event("start", f"recording {rec.path}", source="recorder",
                        detail={"devices": sorted({e.device for e in decoders.entries()}),
                                **(settings or {})})
        while not stop.is_set():
            now = time.monotonic_ns()
            if deadline is not None and now >= deadline:
                break
            if now >= next_window:
                write_window()
                next_window = now + window_ns
            timeout = min(rec.seconds_to_flush(), (next_window - now) / 1e9)
            if deadline is not None:
                timeout = min(timeout, (deadline - now) / 1e9)
            try:
                got = take(bus.recv(timeout=max(timeout, 0.001)))
            except can.CanError as exc:  # BusError is one: the embedded bus too
                receive_failed(exc)
            rec.flush_if_due()
            if got and batch_s > 0 and got < MAX_BATCH:
                stop.wait(min(batch_s, timeout))  # frames gather: a wake-up per batch, not per frame
            while not events.empty():
                event = events.get_nowait()
                if event is None:
                    continue
                _write_event(rec, event)
                if event.get("kind") == STOP_KIND:
                    stop.set()
        # frames queued before the stop were on the bus during the recording: take them too
        try:
            take(bus.recv(timeout=0.0), until=time.time())
        except can.CanError as exc:
            receive_failed(exc)
        end = timing.last_ns if timing.last_ns is not None else time.time_ns()
        write_window()
        run_rows = tuple(timing.run(end))
        for row in run_rows:
            rec.write_timing(row, time_ns=end)
        drops = kernel_drops()
        if drops:
            rcvbuf = queue0.rcvbuf_bytes if queue0 is not None else "?"
            rec.write_event("fault", f"the kernel dropped {drops} frame(s) the recorder did not "
                            f"read in time (socket receive buffer {rcvbuf} bytes)",
                            source="recorder", detail={"kernel_drops": drops})
        rec.write_event("stop", f"{seen} frames seen, {rec.frames} written", source="recorder",
                        detail={"frames_seen": seen, "frames_written": rec.frames,
                                "decoded": rec.decoded, "decode_errors": rec.decode_errors,
                                "kernel_drops": drops})
    if rec.frames != seen:  # cannot happen unless a write was lost: say so loudly
        raise RecordingError(f"recorder saw {seen} frames but wrote {rec.frames} to {rec.path}")
    return dataclasses.replace(summary(), timing=run_rows, kernel_drops=drops)
