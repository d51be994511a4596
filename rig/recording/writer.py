"""``McapRecorder``: every CAN frame to MCAP, crash-safe.

Crash safety: chunks are small and the chunk in progress is closed and the
file flushed at least every ``flush_interval_ns`` (100 ms by default), so
after a ``kill -9`` the operating system holds everything up to the last
flush; no fsync is done (a kill loses no page cache, a power cut might).
"""

from __future__ import annotations

import json
import os
import time
from enum import Enum
from types import TracebackType
from typing import Any, Callable, Mapping

import can

from rig.errors import FrameError, RecordingError
from rig.recording.mcapfile import ChunkedWriter
from rig.recording.pbwire import RawFrames, SignalValues
from rig.recording.reader import seconds_to_ns
from rig.recording.schemas import TIMING_FIELDS, rig_schemas
from rig.recording.signals import SignalDecoders
from rig.recording.topics import EVENTS_TOPIC, RAW_TOPIC, TIMING_TOPIC

PROFILE = "hilrig"
DBC_MEDIA_TYPE = "application/x-dbc"  # no registered type exists; the common one
FLUSH_INTERVAL_NS = 100_000_000  # the most a crash loses, by default


class Compression(Enum):
    """Chunk compression."""

    NONE = ""
    LZ4 = "lz4"
    ZSTD = "zstd"


class McapRecorder:
    """Writes raw frames, decoded signals, rig events and timing statistics.

    Lifecycle: ``open()``, ``write_*()``, ``close()`` (or a ``with`` block).
    Times are integer nanoseconds; a frame's log time is its bus timestamp.

    Args:
        path: the ``.mcap`` file to create (its folder is created too).
        decoders: which frame IDs to decode, or ``None`` for raw frames only.
        compression: chunk compression.
        chunk_size: bytes after which a chunk is closed regardless of time.
        flush_interval_ns: the most data a crash may lose, in time.
        metadata: written once as MCAP metadata ``"hilrig"`` (settings of the run).
        clock: monotonic ns clock that paces flushing (injectable for tests).
    """

    def __init__(self, path: str | os.PathLike, *, decoders: SignalDecoders | None = None,
                 compression: Compression = Compression.ZSTD, chunk_size: int = 64 * 1024,
                 flush_interval_ns: int = FLUSH_INTERVAL_NS,
                 metadata: Mapping[str, str] | None = None,
                 clock: Callable[[], int] = time.monotonic_ns) -> None:
        if flush_interval_ns <= 0 or chunk_size <= 0:
            raise RecordingError(f"flush_interval_ns ({flush_interval_ns}) and chunk_size "
                                 f"({chunk_size}) must be positive")
        self.path = os.fspath(path)
        self.decoders = decoders
        self.compression = compression
        self.chunk_size = chunk_size
        self.flush_interval_ns = flush_interval_ns
        self.metadata = dict(metadata or {})
        self._clock = clock
        self._writer: ChunkedWriter | None = None
        self._stream: Any = None
        self._next_flush = 0
        self._decoded: dict[int, tuple[int, Any, Any]] = {}
        self.last_timestamp_ns: int | None = None
        self.frames = 0          # raw frames written
        self.decoded = 0         # decoded messages written
        self.decode_errors = 0   # frames of a known ID that did not decode
        self.events = 0
        self.timing = 0

    # lifecycle ---------------------------------------------------------------
    def open(self) -> "McapRecorder":
        """Create the file and write the header, schemas and channels."""
        if self._writer is not None:
            raise RecordingError(f"recording {self.path} is already open")
        try:
            os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
            self._stream = open(self.path, "wb")
        except OSError as exc:
            raise RecordingError(f"cannot create recording {self.path}: {exc}") from exc
        # every index MCAP has: Foxglove's reader (@mcap/core McapIndexedReader) refuses to play
        # chunks without message index records (tests/test_foxglove_reader.py)
        w = self._writer = ChunkedWriter(self._stream, chunk_size=self.chunk_size,
                                         compression=self.compression.value)
        w.start(profile=PROFILE, library="hilrig")
        fixed = rig_schemas()
        self._raw_frames = RawFrames(fixed["CanFrame"].cls)
        self._raw = self._channel(RAW_TOPIC, fixed["CanFrame"])
        self._events = self._channel(EVENTS_TOPIC, fixed["RigEvent"])
        self._timing = self._channel(TIMING_TOPIC, fixed["TimingStats"])
        for entry in self.decoders.entries() if self.decoders else ():
            channel = self._channel(entry.topic, entry.schema, entry.channel_metadata())
            self._decoded[entry.frame_id] = (channel, entry, SignalValues(
                entry.schema.cls, entry.schema.fields, entry.signals))
        self._attach_dbcs()
        if self.metadata:
            w.add_metadata(PROFILE, {str(k): str(v) for k, v in self.metadata.items()})
        self.flush()
        return self

    def _channel(self, topic: str, schema: Any, metadata: Mapping[str, str] | None = None) -> int:
        w = self._require()
        return w.register_channel(topic, "protobuf",
                                  w.register_schema(schema.name, "protobuf", schema.data),
                                  dict(metadata or {}))

    def _attach_dbcs(self) -> None:
        """Each decoded device's DBC, with the frame IDs in use, as an MCAP attachment."""
        w = self._require()
        now = time.time_ns()
        for device, db in (self.decoders.databases if self.decoders else {}).items():
            w.add_attachment(now, now, f"{device}.dbc", DBC_MEDIA_TYPE, db.as_dbc_string().encode())

    def close(self) -> None:
        """Write the summary and close the file (idempotent)."""
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        try:
            writer.finish()
            self._stream.close()
        except OSError as exc:
            raise RecordingError(f"cannot finish recording {self.path}: {exc}") from exc

    @property
    def is_open(self) -> bool:
        return self._writer is not None

    def __enter__(self) -> "McapRecorder":
        return self.open() if self._writer is None else self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # writing -----------------------------------------------------------------
    def _require(self) -> ChunkedWriter:
        if self._writer is None:
            raise RecordingError(f"recording {self.path} is not open")
        return self._writer

    def write_frame(self, msg: can.Message, *, timestamp_ns: int | None = None) -> bool:
        """Record one frame (raw always; decoded when its ID is known and it decodes).

        Args:
            msg: the frame as received.
            timestamp_ns: its bus timestamp in ns; default ``msg.timestamp`` in ns.

        Returns:
            Whether a decoded message was written too.
        """
        w = self._require()
        t = seconds_to_ns(msg.timestamp) if timestamp_ns is None else timestamp_ns
        self.last_timestamp_ns = t
        data = bytes(msg.data)
        w.add_message(self._raw, t, self._raw_frames.encode(t, msg, data), self.frames)
        self.frames += 1
        decoded = False
        target = self._decoded.get(msg.arbitration_id)
        if target is not None and not (msg.is_error_frame or msg.is_remote_frame):
            channel, entry, values = target
            try:
                message = values.encode(entry.codec.decode(data))
            except (FrameError, ValueError, KeyError, IndexError):
                self.decode_errors += 1  # bad DLC, bad value: the raw frame is kept
            else:
                w.add_message(channel, t, message, self.decoded)
                self.decoded += 1
                decoded = True
        self.flush_if_due()
        return decoded

    def write_event(self, kind: str, text: str = "", *, source: str = "",
                    detail: Mapping[str, Any] | None = None, time_ns: int | None = None) -> None:
        """Record a rig event (start, stop, settings, fault, exit, ...).

        ``time_ns`` defaults to now on the epoch clock python-can stamps frames with.
        """
        w = self._require()
        t = time.time_ns() if time_ns is None else int(time_ns)
        try:
            detail_json = json.dumps(dict(detail or {}), sort_keys=True, default=str)
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"event {kind!r}: detail is not JSON: {exc}") from exc
        event = rig_schemas()["RigEvent"].cls(time_ns=t, kind=kind, source=source, text=text,
                                              detail_json=detail_json)
        w.add_message(self._events, t, event.SerializeToString(), self.events)
        self.events += 1
        self.flush_if_due()

    def write_timing(self, stats: Mapping[str, Any], *, time_ns: int) -> None:
        """Record timing statistics; keys are fields of ``hilrig.TimingStats``."""
        w = self._require()
        unknown = set(stats) - TIMING_FIELDS
        if unknown:
            raise RecordingError(f"timing statistics: unknown field(s) {sorted(unknown)}")
        msg = rig_schemas()["TimingStats"].cls(time_ns=time_ns, **{
            k: v for k, v in stats.items() if k != "time_ns" and v is not None})
        w.add_message(self._timing, time_ns, msg.SerializeToString(), self.timing)
        self.timing += 1
        self.flush_if_due()

    def flush(self) -> None:
        """Close the chunk in progress and flush the file to the OS."""
        w = self._require()
        try:
            w.flush()
        except OSError as exc:
            raise RecordingError(f"cannot write recording {self.path}: {exc}") from exc
        self._next_flush = self._clock() + self.flush_interval_ns

    def flush_if_due(self) -> None:
        """Flush if the last flush is ``flush_interval_ns`` old."""
        if self._clock() >= self._next_flush:
            self.flush()

    def seconds_to_flush(self) -> float:
        """Seconds until the next flush is due (a receive timeout for idle loops)."""
        return max(0.0, (self._next_flush - self._clock()) / 1e9)
