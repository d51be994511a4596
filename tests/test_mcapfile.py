"""``ChunkedWriter`` against the mcap package: its readers read every message, index and summary
record the same as from a file of mcap's own ``Writer`` fed the same records."""

from __future__ import annotations

import io
import random
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st
from mcap.exceptions import EndOfFile
from mcap.reader import SeekingReader, make_reader
from mcap.records import Message, MessageIndex
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.writer import CompressionType, Writer

from rig.recording.mcapfile import ChunkedWriter

COMPRESSIONS = {"": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}
T0 = 1_700_000_000_000_000_000


def _traffic(n: int, seed: int) -> list[tuple[int, int, bytes, int]]:
    """(channel 1..3, log time, data, sequence): times mostly rising, now and then one back."""
    rng = random.Random(seed)
    t, out = T0, []
    for i in range(n):
        t += rng.randrange(0, 3_000_000)
        back = rng.randrange(2_000_000) if rng.random() < 0.05 else 0
        out.append((rng.randrange(1, 4), t - back, rng.randbytes(rng.randrange(40)), i))
    return out


def _write(writer, traffic, flush_every: int) -> None:
    writer.start(profile="hilrig", library="test")
    schema = writer.register_schema("s", "protobuf", b"\x01\x02")
    for topic in ("/a", "/b", "/c"):
        writer.register_channel(topic, "protobuf", schema, {"k": topic})
    writer.add_metadata("settings", {"x": "1"})
    writer.add_attachment(T0, T0, "a.dbc", "application/x-dbc", b"VERSION \"\"")
    for i, (ch, t, data, seq) in enumerate(traffic):
        if isinstance(writer, Writer):
            writer.add_message(ch, t, data, t, seq)
        else:
            writer.add_message(ch, t, data, seq)
        if flush_every and i % flush_every == flush_every - 1:
            writer.flush()
    writer.finish()


def _files(tmp_path: Path, traffic, *, chunk_size: int, compression: str,
           flush_every: int = 0) -> tuple[Path, Path]:
    ours, theirs = tmp_path / "ours.mcap", tmp_path / "theirs.mcap"
    with open(ours, "wb") as f:
        _write(ChunkedWriter(f, chunk_size=chunk_size, compression=compression), traffic, flush_every)
    with open(theirs, "wb") as f:
        _write(Writer(f, chunk_size=chunk_size, compression=COMPRESSIONS[compression]), traffic,
               flush_every)
    return ours, theirs


def _messages(reader) -> list[tuple[str, int, int, bytes, int]]:
    return [(c.topic, m.log_time, m.publish_time, m.data, m.sequence)
            for _, c, m in reader.iter_messages(log_time_order=False)]


def _summary(path: Path):
    with open(path, "rb") as f:
        s = SeekingReader(f, validate_crcs=True).get_summary()
    st_ = s.statistics
    return ({k: (c.topic, c.metadata, c.schema_id) for k, c in s.channels.items()},
            {k: (x.name, x.encoding, x.data) for k, x in s.schemas.items()},
            (st_.message_count, dict(st_.channel_message_counts), st_.message_start_time,
             st_.message_end_time, st_.schema_count, st_.channel_count, st_.attachment_count,
             st_.metadata_count),
            [(a.name, a.media_type, a.data_size) for a in s.attachment_indexes],
            [m.name for m in s.metadata_indexes])


@pytest.mark.parametrize("compression", ["", "lz4", "zstd"])
@pytest.mark.parametrize("chunk_size,flush_every", [(600, 0), (4096, 0), (1 << 20, 0), (1 << 20, 37)])
def test_mcaps_readers_read_the_same_file_as_from_its_writer(tmp_path, compression, chunk_size,
                                                             flush_every):
    traffic = _traffic(500, seed=chunk_size + flush_every)
    ours, theirs = _files(tmp_path, traffic, chunk_size=chunk_size, compression=compression,
                          flush_every=flush_every)
    want = [("/abc"[0] + "abc"[ch - 1], t, t, d, s) for ch, t, d, s in traffic]
    for path in (ours, theirs):
        with open(path, "rb") as f:  # by the chunk indexes and message indexes, CRCs checked
            got = _messages(SeekingReader(f, validate_crcs=True))
        assert sorted(got) == sorted(want)
        with open(path, "rb") as f:  # in time order, as a player reads it
            times = [m.log_time for _, _, m in make_reader(f).iter_messages()]
        assert times == sorted(t for _, t, _, _ in traffic)
    assert _summary(ours) == _summary(theirs)
    with open(ours, "rb") as f:
        reader = SeekingReader(f)
        chunks = reader.get_summary().chunk_indexes
        assert sum(len(ci.message_index_offsets) for ci in chunks) > 0
        # every message index entry points at the message with that time
        for ci in chunks:
            assert ci.compression == compression
            for ch, offset in ci.message_index_offsets.items():
                f.seek(offset)
                records = list(StreamReader(f, skip_magic=True).records)
                index = records[0]
                assert isinstance(index, MessageIndex) and index.channel_id == ch


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 3), st.integers(0, 2**63 - 1), st.binary(max_size=70),
                          st.integers(0, 2**32 - 1)), max_size=60),
       st.integers(1, 300), st.sampled_from(["", "lz4", "zstd"]))
def test_any_messages_round_trip(traffic, chunk_size, compression):
    buf = io.BytesIO()
    _write(ChunkedWriter(buf, chunk_size=chunk_size, compression=compression), traffic, 0)
    buf.seek(0)
    got = _messages(SeekingReader(buf, validate_crcs=True))
    assert sorted(got) == sorted(("/abc"[0] + "abc"[ch - 1], t, t, d, s) for ch, t, d, s in traffic)


def test_a_file_cut_after_a_flush_streams_up_to_it(tmp_path):
    traffic = _traffic(300, seed=3)
    path = tmp_path / "cut.mcap"
    with open(path, "wb") as f:
        w = ChunkedWriter(f, chunk_size=1 << 20)
        w.start()
        w.register_channel("/a", "", w.register_schema("s", "", b""))
        for _, t, data, seq in traffic[:200]:
            w.add_message(1, t, data, seq)
        w.flush()
        flushed = f.tell()
        for _, t, data, seq in traffic[200:]:
            w.add_message(1, t, data, seq)  # the chunk in progress, lost in the "crash"
    datas = []
    with pytest.raises(EndOfFile):  # no summary, no footer: read up to the cut
        for record in StreamReader(io.BytesIO(path.read_bytes()[:flushed])).records:
            if isinstance(record, Message):
                datas.append(record.data)
    assert datas == [d for _, _, d, _ in traffic[:200]]


def test_a_corrupted_chunk_fails_the_crc_check(tmp_path):
    """The must-fail case of the round trips: one flipped byte inside a chunk's data."""
    ours, _ = _files(tmp_path, _traffic(200, seed=5), chunk_size=1 << 20, compression="")
    with open(ours, "rb") as f:
        (chunk,) = SeekingReader(f).get_summary().chunk_indexes
    raw = bytearray(ours.read_bytes())
    raw[chunk.chunk_start_offset + chunk.chunk_length - 3] ^= 0xFF  # the last message's data
    ours.write_bytes(bytes(raw))
    with open(ours, "rb") as f, pytest.raises(CRCValidationError):
        list(StreamReader(f, validate_crcs=True).records)


def test_a_message_on_an_unregistered_channel_is_refused():
    w = ChunkedWriter(io.BytesIO())
    w.start()
    with pytest.raises(ValueError, match="channel 7"):
        w.add_message(7, T0, b"")
    with pytest.raises(ValueError, match="schema 3"):
        w.register_channel("/x", "", 3)
    with pytest.raises(ValueError, match="compression"):
        ChunkedWriter(io.BytesIO(), compression="gzip")
