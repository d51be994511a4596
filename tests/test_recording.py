"""MCAP recording: round trips, decode failures, truncation, recovery, python-can io."""

from __future__ import annotations

import random
from pathlib import Path

import can
import cantools
import pytest
from hypothesis import given, strategies as st
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from rig.errors import RecordingError
from rig.recording import (Compression, McapRecorder, RAW_TOPIC, SignalDecoders, Truncation,
                           iter_recorded, read_messages, recover)
from rig.recording.reader import ns_to_seconds, seconds_to_ns

DBC_DIR = Path(__file__).resolve().parents[1] / "firmware_sim" / "hydraulic"
T0 = 1_700_000_000_123_456_789


def hydraulic_db():
    return cantools.database.load_file(str(DBC_DIR / "hydraulic.dbc"))


def random_frames(n: int, seed: int = 1) -> list[tuple[int, can.Message]]:
    """Frames of every kind, with integer ns bus timestamps."""
    rng = random.Random(seed)
    out, t = [], T0
    for i in range(n):
        t += rng.randrange(1, 2_000_000)
        kind = i % 6
        if kind == 0:  # FD with BRS/ESI, 64 bytes
            msg = can.Message(arbitration_id=rng.randrange(0x800), is_extended_id=False,
                              is_fd=True, bitrate_switch=True, error_state_indicator=True,
                              data=rng.randbytes(64))
        elif kind == 1:
            msg = can.Message(arbitration_id=rng.randrange(1 << 29), is_extended_id=True,
                              data=rng.randbytes(rng.randrange(9)), channel="can1")
        elif kind == 2:
            msg = can.Message(arbitration_id=0x123, is_extended_id=False, is_remote_frame=True,
                              dlc=5)
        elif kind == 3:
            msg = can.Message(is_error_frame=True, arbitration_id=0, is_extended_id=False)
        else:  # the device's own frames, decodable
            msg = can.Message(arbitration_id=0x181 if kind == 4 else 0x201, is_extended_id=False,
                              data=rng.randbytes(7 if kind == 4 else 4))
        out.append((t, msg))
    return out


@pytest.mark.parametrize("compression", list(Compression))
def test_round_trip_with_mcap_package_bit_identical(tmp_path, compression):
    path = tmp_path / "x.mcap"
    frames = random_frames(600)
    decoders = SignalDecoders.from_dbc("hydraulic", DBC_DIR / "hydraulic.dbc")
    with McapRecorder(path, decoders=decoders, compression=compression) as rec:
        for t, msg in frames:
            rec.write_frame(msg, timestamp_ns=t)
    db = hydraulic_db()
    raw, decoded = [], {}
    with open(path, "rb") as f:  # the mcap package's own reader and protobuf decoder
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, proto in reader.iter_decoded_messages():
            if channel.topic == RAW_TOPIC:
                raw.append((message.log_time, proto))
            else:
                decoded.setdefault(channel.topic, []).append((message.log_time, proto))
    assert len(raw) == len(frames)
    for (t, msg), (log_time, proto) in zip(frames, raw):
        assert log_time == t == proto.timestamp_ns
        assert proto.data == bytes(msg.data)
        assert (proto.arbitration_id, proto.dlc, proto.is_fd, proto.bitrate_switch,
                proto.error_state_indicator, proto.is_remote_frame, proto.is_error_frame,
                proto.is_extended_id) == (msg.arbitration_id, msg.dlc, msg.is_fd,
                                          msg.bitrate_switch, msg.error_state_indicator,
                                          msg.is_remote_frame, msg.is_error_frame,
                                          msg.is_extended_id)
    # decoded signals equal an independent DBC decode of the raw bytes
    sensors = [(t, m) for t, m in frames if m.arbitration_id == 0x181 and not m.is_extended_id
               and not m.is_fd and not m.is_remote_frame]
    got = decoded["/can/hydraulic/HYD_Sensors"]
    assert len(got) == len(sensors)
    for (t, msg), (log_time, proto) in zip(sensors, got):
        want = db.decode_message(0x181, bytes(msg.data), decode_choices=False)
        assert log_time == t
        for name, value in want.items():
            assert getattr(proto, name) == pytest.approx(value, abs=1e-12)


def test_undecodable_frames_keep_their_raw_frame(tmp_path):
    path = tmp_path / "bad.mcap"
    decoders = SignalDecoders.from_dbc("hydraulic", DBC_DIR / "hydraulic.dbc")
    frames = [can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False),  # short
              can.Message(arbitration_id=0x7FF, data=b"\x01\x02", is_extended_id=False),  # unknown
              can.Message(arbitration_id=0x201, data=b"\x00\x01\x00\x10", is_extended_id=False)]
    with McapRecorder(path, decoders=decoders) as rec:
        results = [rec.write_frame(m, timestamp_ns=T0 + i) for i, m in enumerate(frames)]
    assert results == [False, False, True]
    assert rec.decode_errors == 1
    assert [bytes(m.data) for m in read_messages(path)] == [bytes(m.data) for m in frames]


@given(st.floats(min_value=1e7, max_value=4e9, allow_nan=False))
def test_seconds_ns_round_trip_is_exact_for_epoch_times(seconds):
    # from ~4.5e6 s on, a float's resolution is coarser than 1 ns: nothing is lost
    assert ns_to_seconds(seconds_to_ns(seconds)) == seconds


@given(st.floats(min_value=0, max_value=4e9, allow_nan=False))
def test_seconds_to_ns_is_within_half_a_nanosecond(seconds):
    from fractions import Fraction
    assert abs(Fraction(seconds_to_ns(seconds)) - Fraction(seconds) * 10**9) <= Fraction(1, 2) + 1e-6


def test_events_and_timing_round_trip(tmp_path):
    path = tmp_path / "ev.mcap"
    with McapRecorder(path) as rec:
        rec.write_event("fault", "over-pressure", source="hydraulic", detail={"code": 4},
                        time_ns=T0)
        rec.write_timing({"scope": "run", "device": "gyro", "round_trip_p99_us": 312.5,
                          "deadline_misses": 3}, time_ns=T0 + 1)
        with pytest.raises(RecordingError, match="round_trip_p99"):
            rec.write_timing({"round_trip_p99": 1.0}, time_ns=T0 + 2)
    got = {r.topic: r.decode() for r in iter_recorded(path)}
    assert got["/rig/events"].kind == "fault" and got["/rig/events"].detail_json == '{"code": 4}'
    assert got["/rig/timing"].round_trip_p99_us == 312.5
    assert got["/rig/timing"].deadline_misses == 3


def _write(path: Path, n: int) -> None:
    with McapRecorder(path, chunk_size=2048) as rec:
        for t, msg in random_frames(n):
            rec.write_frame(msg, timestamp_ns=t)


@pytest.mark.parametrize("keep", [0.2, 0.5, 0.75])
def test_truncated_file_raises_reads_prefix_and_recovers(tmp_path, keep):
    path = tmp_path / "t.mcap"
    _write(path, 3000)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(RecordingError, match="truncated or damaged"):
        list(read_messages(cut))
    prefix = list(read_messages(cut, truncation=Truncation.STOP))
    full = list(read_messages(path))
    assert 0 < len(prefix) < len(full)
    assert [bytes(m.data) for m in prefix] == [bytes(m.data) for m in full[: len(prefix)]]
    fixed = tmp_path / "fixed.mcap"
    assert recover(cut, fixed) >= len(prefix)
    assert [m.timestamp for m in read_messages(fixed)] == [m.timestamp for m in prefix]
    with open(fixed, "rb") as f:  # clean: the seeking reader finds a summary
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count >= len(prefix)


def test_cut_in_summary_section_keeps_every_message(tmp_path):
    path = tmp_path / "t.mcap"
    _write(path, 500)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:-40])  # the footer and part of the summary gone
    with pytest.raises(RecordingError):
        list(read_messages(cut))
    assert len(list(read_messages(cut, truncation=Truncation.STOP))) == 500


@pytest.mark.parametrize("content", [b"", b"hello, not an mcap file" * 10,
                                     b"\x89MCAP0\r\n" + bytes(range(256)) * 4])
def test_garbage_gives_recording_error(tmp_path, content):
    path = tmp_path / "g.mcap"
    path.write_bytes(content)
    with pytest.raises(RecordingError, match=str(path)):
        list(iter_recorded(path))
    with pytest.raises(RecordingError):
        recover(path, tmp_path / "out.mcap")


def test_missing_file_and_closed_recorder(tmp_path):
    with pytest.raises(RecordingError, match="cannot open"):
        list(iter_recorded(tmp_path / "nope.mcap"))
    rec = McapRecorder(tmp_path / "c.mcap")
    with pytest.raises(RecordingError, match="not open"):
        rec.write_frame(can.Message(arbitration_id=1))


def test_python_can_logger_and_logreader_round_trip(tmp_path):
    from importlib.metadata import entry_points
    if not any(ep.name == ".mcap" for ep in entry_points(group="can.io.message_writer")):
        pytest.skip("hilrig is not installed (pip install -e .): no can.io entry points")
    path = tmp_path / "can.mcap"
    frames = [m for _, m in random_frames(200)]
    for i, m in enumerate(frames):
        m.timestamp = 1_700_000_000.0 + i * 0.000123
    with can.Logger(str(path)) as logger:
        for m in frames:
            logger(m)
    back = list(can.LogReader(str(path)))
    assert len(back) == len(frames)
    for a, b in zip(frames, back):
        assert a.equals(b, timestamp_delta=None, check_channel=False)
        assert a.timestamp == b.timestamp
