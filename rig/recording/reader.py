"""Reading recordings back, tolerant of a truncated tail, and recovering them.

Reading is sequential (``mcap.stream_reader.StreamReader``) so that a file
cut short by a crash or ``kill -9`` reads up to the damage: a killed recorder
leaves no summary section, and a seeking reader would need one.
"""

from __future__ import annotations

import logging
import os
import struct
import zlib
from dataclasses import dataclass
from enum import Enum
from functools import lru_cache
from pathlib import Path
from typing import Iterable, Iterator

import can
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError, Message
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Header, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader

from rig.errors import RecordingError
from rig.recording.topics import RAW_TOPIC

log = logging.getLogger(__name__)

# what a damaged or cut-off stream raises inside the mcap package
_DAMAGE = (McapError, EOFError, struct.error, ValueError, KeyError, IndexError,
           UnicodeDecodeError, zlib.error, MemoryError, RuntimeError)


class Truncation(Enum):
    """What a reader does where a file is cut short or damaged."""

    RAISE = "raise"  # RecordingError naming the file, offset and messages read
    STOP = "stop"    # end there with a warning: every message before the damage


@dataclass(frozen=True)
class Recorded:
    """One message of a recording."""

    topic: str
    schema: Schema | None
    channel: Channel
    message: McapMessage

    @property
    def log_time_ns(self) -> int:
        return self.message.log_time

    def decode(self) -> Message:
        """The protobuf message (raises RecordingError if it does not parse)."""
        if self.schema is None or self.schema.encoding != "protobuf":
            raise RecordingError(f"topic {self.topic} has no protobuf schema")
        cls = _message_class(self.schema.name, self.schema.data)
        try:
            return cls.FromString(self.message.data)
        except DecodeError as exc:
            raise RecordingError(f"topic {self.topic}: message at log time "
                                 f"{self.message.log_time} ns does not parse: {exc}") from exc


@lru_cache(maxsize=256)
def _message_class(name: str, fds_bytes: bytes) -> type[Message]:
    fds = descriptor_pb2.FileDescriptorSet.FromString(fds_bytes)
    return message_factory.GetMessages(list(fds.file), pool=descriptor_pool.DescriptorPool())[name]


def iter_recorded(path: str | os.PathLike, *, topics: Iterable[str] | None = None,
                  truncation: Truncation = Truncation.RAISE) -> Iterator[Recorded]:
    """Every message of ``path`` in file order (the recorder writes in log-time order).

    Raises:
        RecordingError: the file is missing or is not MCAP; with
            ``Truncation.RAISE`` also where it is truncated or damaged.
    """
    wanted = None if topics is None else set(topics)
    try:
        stream = open(path, "rb")
    except OSError as exc:
        raise RecordingError(f"cannot open recording {path}: {exc}") from exc
    with stream:
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        count, header, footer = 0, False, False
        records = StreamReader(stream, record_size_limit=1 << 30).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except _DAMAGE as exc:
                if not header:
                    why = "the file is empty (0 bytes)" if stream.tell() == 0 and not os.path.getsize(path) \
                        else str(exc) or type(exc).__name__
                    raise RecordingError(f"{path} is not an MCAP recording: {why}") from exc
                _damaged(path, stream.tell(), count, str(exc) or type(exc).__name__, truncation)
                return
            if isinstance(record, Header):
                header = True
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, McapMessage):
                channel = channels.get(record.channel_id)
                if channel is None:
                    _damaged(path, stream.tell(), count,
                             f"message on undeclared channel {record.channel_id}", truncation)
                    return
                count += 1
                if wanted is None or channel.topic in wanted:
                    yield Recorded(channel.topic, schemas.get(channel.schema_id), channel, record)
            elif isinstance(record, Footer):
                footer = True
        if not footer:
            _damaged(path, stream.tell(), count, "no footer (the writer did not close it)",
                     truncation)


def _damaged(path: object, offset: int, count: int, why: str, truncation: Truncation) -> None:
    text = (f"recording {path} is truncated or damaged near byte {offset}, after "
            f"{count} messages: {why}; rig.recording.recover() rewrites what is readable")
    if truncation is Truncation.RAISE:
        raise RecordingError(text)
    log.warning("%s", text)


def ns_to_seconds(ns: int) -> float:
    """Integer ns to python-can's float seconds (exact inverse of :func:`seconds_to_ns`)."""
    return ns / 1_000_000_000  # int / int is correctly rounded


def seconds_to_ns(seconds: float) -> int:
    """python-can's float seconds to integer ns, losing nothing the float holds."""
    whole = int(seconds)
    return whole * 1_000_000_000 + round((seconds - whole) * 1e9)  # the fraction is exact


def frame_to_message(frame: Message) -> can.Message:
    """A raw ``hilrig.CanFrame`` as a ``can.Message``."""
    return can.Message(
        timestamp=ns_to_seconds(frame.timestamp_ns), arbitration_id=frame.arbitration_id,
        is_extended_id=frame.is_extended_id, is_remote_frame=frame.is_remote_frame,
        is_error_frame=frame.is_error_frame, is_fd=frame.is_fd,
        bitrate_switch=frame.bitrate_switch, error_state_indicator=frame.error_state_indicator,
        dlc=frame.dlc, data=frame.data, channel=frame.channel or None, is_rx=frame.is_rx,
        check=False)


def read_messages(path: str | os.PathLike, *,
                  truncation: Truncation = Truncation.RAISE) -> Iterator[can.Message]:
    """The raw CAN frames of a recording as ``can.Message``, in recorded order."""
    for rec in iter_recorded(path, topics=(RAW_TOPIC,), truncation=truncation):
        yield frame_to_message(rec.decode())


def recover(path: str | os.PathLike, out: str | os.PathLike | None = None) -> int:
    """Rewrite what is readable of ``path`` as a clean, indexed MCAP file.

    Args:
        path: a recording, possibly cut short by a crash.
        out: where to write; ``None`` replaces ``path`` (through a temporary file).

    Returns:
        The number of messages kept.
    """
    from mcap.writer import Writer  # only recovery writes through the generic writer

    target = Path(out) if out is not None else Path(path)
    tmp = target.with_name(target.name + ".recovering")
    count = 0
    try:
        with open(tmp, "wb") as stream:
            writer = Writer(stream)
            writer.start(profile="", library="hilrig recover")
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            for rec in iter_recorded(path, truncation=Truncation.STOP):
                ch = rec.channel
                if ch.id not in channel_ids:
                    sid = 0
                    if rec.schema is not None:
                        if rec.schema.id not in schema_ids:
                            schema_ids[rec.schema.id] = writer.register_schema(
                                rec.schema.name, rec.schema.encoding, rec.schema.data)
                        sid = schema_ids[rec.schema.id]
                    channel_ids[ch.id] = writer.register_channel(
                        ch.topic, ch.message_encoding, sid, dict(ch.metadata))
                m = rec.message
                writer.add_message(channel_ids[ch.id], m.log_time, m.data, m.publish_time,
                                   m.sequence)
                count += 1
            writer.finish()
        os.replace(tmp, target)
    except OSError as exc:
        raise RecordingError(f"cannot recover {path} into {target}: {exc}") from exc
    finally:
        if tmp.exists():
            tmp.unlink()
    return count
