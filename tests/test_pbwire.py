"""The recorder's own encoding of its two per-frame messages against protobuf's."""

from __future__ import annotations

import math
import struct

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rig.recording import pbwire
from rig.recording.pbwire import RawFrames, SignalValues, varint
from rig.recording.schemas import rig_schemas, signal_schemas

CAN_FRAME = rig_schemas()["CanFrame"].cls
SIGNALS = ("Position", "Velocity", "Force_1", "Status")
SCHEMA = signal_schemas("pbwire-test", (("Msg", SIGNALS),))["Msg"]


def _protobuf_raw(t: int, msg: can.Message) -> bytes:
    return CAN_FRAME(
        timestamp_ns=t, arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame, is_fd=msg.is_fd,
        bitrate_switch=msg.bitrate_switch, error_state_indicator=msg.error_state_indicator,
        dlc=msg.dlc, data=bytes(msg.data), channel="" if msg.channel is None else str(msg.channel),
        is_rx=msg.is_rx).SerializeToString()


frames = st.builds(
    lambda aid, ext, rtr, err, fd, brs, esi, data, channel, rx: can.Message(
        arbitration_id=aid if ext else aid & 0x7FF, is_extended_id=ext, is_remote_frame=rtr,
        is_error_frame=err, is_fd=fd, bitrate_switch=brs, error_state_indicator=esi, data=data,
        channel=channel, is_rx=rx, check=False),
    st.integers(0, 0x1FFFFFFF), st.booleans(), st.booleans(), st.booleans(), st.booleans(),
    st.booleans(), st.booleans(), st.binary(max_size=64),
    st.one_of(st.none(), st.text(max_size=20), st.integers(0, 9)), st.booleans())


@settings(max_examples=300, deadline=None)
@given(frames, st.one_of(st.just(0), st.integers(0, (1 << 64) - 1)))
def test_raw_frame_bytes_are_protobufs(msg, t):
    assert RawFrames(CAN_FRAME).encode(t, msg, bytes(msg.data)) == _protobuf_raw(t, msg)


def test_raw_frames_of_a_bus_stay_right_past_the_cache():
    enc = RawFrames(CAN_FRAME)
    for i in range(pbwire.CACHE_MAX * 2 + 3):  # ever new IDs: the cache empties, not grows
        msg = can.Message(arbitration_id=i, is_extended_id=True, data=bytes([i & 0xFF] * (i % 9)),
                          channel="rig0")
        assert enc.encode(10**18 + i, msg, bytes(msg.data)) == _protobuf_raw(10**18 + i, msg)
    assert len(enc._kinds) <= pbwire.CACHE_MAX
    odd = can.Message(arbitration_id=1, data=b"\x01", channel=["a list"])  # python-can allows it
    assert enc.encode(1, odd, b"\x01") == _protobuf_raw(1, odd)


@pytest.mark.parametrize("bad", [-1, 1 << 64])
def test_a_timestamp_outside_uint64_is_refused_as_protobuf_refuses_it(bad):
    msg = can.Message(arbitration_id=1, data=b"\x01")
    with pytest.raises(ValueError):
        _protobuf_raw(bad, msg)
    with pytest.raises(ValueError):
        RawFrames(CAN_FRAME).encode(bad, msg, b"\x01")


def test_varint_against_protobuf():
    for v in (0, 1, 127, 128, 300, 1 << 35, (1 << 64) - 1):
        assert CAN_FRAME(timestamp_ns=v).SerializeToString() == (b"\x08" + varint(v) if v else b"")


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


values = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.just(0.0), st.just(-0.0),
                   st.integers(-(1 << 31), 1 << 31), st.booleans())


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(SIGNALS), values))
def test_signal_values_read_back_as_protobufs_message(decoded):
    enc = SignalValues(SCHEMA.cls, SCHEMA.fields, SIGNALS)
    got = SCHEMA.cls.FromString(enc.encode(decoded))
    want = SCHEMA.cls(**{f: float(decoded[s]) for f, s in zip(SCHEMA.fields, SIGNALS) if s in decoded})
    for field in SCHEMA.fields:  # bit for bit: NaN and -0.0 too
        assert _bits(getattr(got, field)) == _bits(getattr(want, field)), field


def test_a_signal_value_that_is_no_number_fails_as_before():
    enc = SignalValues(SCHEMA.cls, SCHEMA.fields, SIGNALS)
    with pytest.raises(ValueError):
        enc.encode(dict.fromkeys(SIGNALS, "not a number"))
    assert math.isclose(SCHEMA.cls.FromString(enc.encode(dict.fromkeys(SIGNALS, "1.5"))).Velocity, 1.5)


def test_a_raw_frame_schema_in_another_order_is_refused(monkeypatch):
    from rig.recording.schemas import RAW_FRAME
    moved = RAW_FRAME[:9] + (RAW_FRAME[10], RAW_FRAME[9]) + RAW_FRAME[11:]  # channel before data
    monkeypatch.setattr(pbwire, "RAW_FRAME", moved)
    with pytest.raises(RuntimeError, match="not in the order"):
        pbwire._raw_layout()
    monkeypatch.setattr(pbwire, "RAW_FRAME", RAW_FRAME)
    assert pbwire._raw_layout() == (b"\x08", b"\x52")
