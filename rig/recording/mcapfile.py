"""``ChunkedWriter``: an indexed, chunked MCAP file whose per-message cost is one ``struct.pack``.

mcap's ``Writer`` builds a ``Message`` object and makes seven stream writes per message: 10.2 us
of CPU on this project's 2-core machine against 2.6 us here (``bench/bench_recorder.py``), and the
recorder writes two messages a frame, two frames a tick at 1 kHz. This writer packs a message's
record in one call into the chunk in progress and its index entry into a flat list; everything
written once (header, schemas, channels, attachments, metadata, chunk and summary records) is
written by mcap's own record classes, so the file is what mcap's readers and Foxglove's read:
chunks with message indexes, the summary with every index, statistics and summary offsets.

Schemas and channels go to the data section as they are registered, before any message that
uses them, so a file cut short by a crash is still read by a streaming reader up to its last
flushed chunk.
"""

from __future__ import annotations

import struct
import zlib
from typing import IO, Any, Mapping

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Attachment, AttachmentIndex, Channel, Chunk, ChunkIndex, DataEnd, Footer,
                          Header, Metadata, MetadataIndex, Schema, Statistics, SummaryOffset)

MAGIC = b"\x89MCAP0\r\n"
COMPRESSIONS = ("", "lz4", "zstd")
# opcode, record length, channel id, sequence, log time, publish time (the data follows)
_MESSAGE = struct.Struct("<BQHIQQ")
_MESSAGE_FIXED = 22  # bytes of a message record's body before its data
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, entries' byte length


def _compressor(name: str) -> Any:
    if name == "zstd":
        import zstandard
        return zstandard.ZstdCompressor().compress
    if name == "lz4":
        import lz4.frame
        return lz4.frame.compress
    if name == "":
        return None
    raise ValueError(f"MCAP chunk compression {name!r}: not one of {COMPRESSIONS}")


class ChunkedWriter:
    """Writes one MCAP file to ``stream``: ``start()``, ``register_*``/``add_*``, ``finish()``.

    Args:
        stream: a binary file object open for writing at its start.
        chunk_size: uncompressed bytes after which the chunk in progress is closed.
        compression: ``"zstd"``, ``"lz4"`` or ``""``.
    """

    def __init__(self, stream: IO[bytes], *, chunk_size: int = 1 << 20,
                 compression: str = "zstd") -> None:
        if chunk_size <= 0:
            raise ValueError(f"chunk_size {chunk_size} must be positive")
        self._stream = stream
        self._chunk_size = chunk_size
        self._compression = compression
        self._compress = _compressor(compression)
        self._records = RecordBuilder()
        self._chunk = bytearray()
        self._entries: dict[int, list[int]] = {}  # channel id -> [log time, offset, ...] this chunk
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._counts: dict[int, int] = {}  # channel id -> messages in earlier chunks
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._start_time: int | None = None
        self._end_time = 0
        self._started = self._finished = False

    # lifecycle ---------------------------------------------------------------
    def start(self, profile: str = "", library: str = "") -> None:
        if self._started:
            raise ValueError("the MCAP file is already started")
        self._started = True
        self._stream.write(MAGIC)
        Header(profile=profile, library=library).write(self._records)
        self._write_records()

    def finish(self) -> None:
        """Close the last chunk, write the summary and the footer (the stream stays open)."""
        if self._finished:
            return
        self._finished = True
        self._close_chunk()
        DataEnd(data_section_crc=0).write(self._records)
        self._write_records()
        summary_start = self._stream.tell()
        summary = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: Any) -> None:
            begin = summary.count
            for record in records:
                record.write(summary)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + begin,
                                         group_length=summary.count - begin))

        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        group(Opcode.STATISTICS, [self._statistics()])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offsets_start = summary_start + summary.count
        for offset in offsets:
            offset.write(summary)
        data = summary.end()
        # the footer's CRC covers the summary and the footer's fields before the CRC
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offsets_start),
                         zlib.crc32(data))
        self._stream.write(data)
        Footer(summary_start=summary_start, summary_offset_start=offsets_start,
               summary_crc=crc).write(self._records)
        self._write_records()
        self._stream.write(MAGIC)

    def flush(self) -> None:
        """Close the chunk in progress (if it holds a message) and flush the stream."""
        self._close_chunk()
        self._stream.flush()

    # records -----------------------------------------------------------------
    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas[schema.id] = schema
        schema.write(self._records)
        self._write_records()
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: Mapping[str, str] | None = None) -> int:
        if schema_id and schema_id not in self._schemas:
            raise ValueError(f"channel {topic!r}: schema {schema_id} is not registered")
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=dict(metadata or {}))
        self._channels[channel.id] = channel
        self._entries[channel.id] = []
        self._counts[channel.id] = 0
        channel.write(self._records)
        self._write_records()
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data: bytes, sequence: int = 0) -> None:
        """One message (its publish time is its log time) into the chunk in progress."""
        chunk = self._chunk
        try:
            self._entries[channel_id] += (log_time, len(chunk))
        except KeyError:
            raise ValueError(f"MCAP message on channel {channel_id}: not registered") from None
        chunk += _MESSAGE.pack(Opcode.MESSAGE, _MESSAGE_FIXED + len(data), channel_id, sequence,
                               log_time, log_time)
        chunk += data
        if len(chunk) > self._chunk_size:
            self._close_chunk()

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str,
                       data: bytes) -> None:
        self._close_chunk()
        offset = self._stream.tell()
        Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type,
                   data=data).write(self._records)
        self._attachment_indexes.append(AttachmentIndex(
            offset=offset, length=self._records.count, create_time=create_time,
            log_time=log_time, data_size=len(data), name=name, media_type=media_type))
        self._write_records()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        self._close_chunk()
        offset = self._stream.tell()
        Metadata(name=name, metadata=dict(data)).write(self._records)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=self._records.count,
                                                    name=name))
        self._write_records()

    # internals ---------------------------------------------------------------
    def _write_records(self) -> None:
        self._stream.write(self._records.end())

    def _close_chunk(self) -> None:
        if not self._chunk:
            return
        raw = bytes(self._chunk)
        self._chunk.clear()
        used = {ch: e for ch, e in self._entries.items() if e}
        start = min(min(e[0::2]) for e in used.values())
        end = max(max(e[0::2]) for e in used.values())
        self._start_time = start if self._start_time is None else min(self._start_time, start)
        self._end_time = max(self._end_time, end)
        data = raw if self._compress is None else self._compress(raw)
        chunk_start = self._stream.tell()
        Chunk(message_start_time=start, message_end_time=end, uncompressed_size=len(raw),
              uncompressed_crc=zlib.crc32(raw), compression=self._compression,
              data=data).write(self._records)
        chunk_length = self._records.count
        self._write_records()
        index_start = self._stream.tell()
        offsets: dict[int, int] = {}
        parts = []
        at = index_start
        for channel_id, entries in used.items():
            offsets[channel_id] = at
            body = struct.pack(f"<{len(entries)}Q", *entries)
            parts += (_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + len(body), channel_id, len(body)),
                      body)
            at += _INDEX_HEAD.size + len(body)
            self._counts[channel_id] += len(entries) // 2
            entries.clear()
        self._stream.write(b"".join(parts))
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_start,
            chunk_length=chunk_length, message_index_offsets=offsets,
            message_index_length=at - index_start, compression=self._compression,
            compressed_size=len(data), uncompressed_size=len(raw)))

    def _statistics(self) -> Statistics:
        return Statistics(
            message_count=sum(self._counts.values()), schema_count=len(self._schemas),
            channel_count=len(self._channels), attachment_count=len(self._attachment_indexes),
            metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunk_indexes),
            message_start_time=self._start_time or 0, message_end_time=self._end_time,
            channel_message_counts={ch: n for ch, n in self._counts.items() if n})
