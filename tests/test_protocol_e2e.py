"""E2E Profile 1: CRC-8 SAE J1850, protection, receiver classification."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rig.errors import FrameError
from rig.protocol import (COUNTER_MODULUS, E2EReceiver, E2EStatus, crc8_sae_j1850, e2e_crc,
                          load_protocol, protect)
from rig.protocol.e2e import crc_function, python_crc_function

FID = 0x181


def _bitwise_crc8(data: bytes) -> int:
    """The textbook bit-at-a-time CRC-8 SAE J1850, independent of the tables."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def test_crc8_check_value() -> None:
    assert crc8_sae_j1850(b"123456789") == 0x4B == _bitwise_crc8(b"123456789")


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(min_size=2, max_size=64))
def test_table_crc_equals_reference(frame_id: int, data: bytes) -> None:
    expected = _bitwise_crc8(bytes((frame_id & 0xFF, frame_id >> 8)) + data[1:])
    assert e2e_crc(frame_id, data) == expected
    assert crc_function(frame_id, len(data))(data) == expected  # in C where it is built
    assert python_crc_function(frame_id, len(data))(data) == expected


@pytest.mark.parametrize("device", ["hydraulic", "gyro", "electrostatic"])
def test_codec_crc_uses_data_id(device: str) -> None:
    codec = load_protocol(device).sensors
    data = codec.encode({}, counter=3)
    assert data[0] == e2e_crc(codec.frame_id, data)
    assert data[0] != e2e_crc(codec.frame_id ^ 0x100, data)  # one flipped ID bit: always caught
    assert protect(codec.frame_id, b"\x00" + data[1:], 3) == data


def _frames(n: int, start: int = 0, length: int = 6) -> list[bytes]:
    return [protect(FID, bytes([0, 0]) + bytes([(i * 7) & 0xFF] * (length - 2)), start + i)
            for i in range(n)]


def test_first_then_ok() -> None:
    rx = E2EReceiver()
    results = [rx.check(FID, f) for f in _frames(3 * COUNTER_MODULUS)]  # wraps twice
    assert results[0].status is E2EStatus.INITIAL
    assert all(r.status is E2EStatus.OK and r.lost == 0 for r in results[1:])
    assert [r.counter for r in results[:16]] == [i % 15 for i in range(16)]


@pytest.mark.parametrize("lost", [1, 2, 5, 13])
@pytest.mark.parametrize("start", [0, 9])
def test_lost_frames_are_counted(lost: int, start: int) -> None:
    rx = E2EReceiver()
    frames = _frames(lost + 3, start)
    assert rx.check(FID, frames[0]).status is E2EStatus.INITIAL
    assert rx.check(FID, frames[1]).status is E2EStatus.OK
    result = rx.check(FID, frames[2 + lost])
    assert (result.status, result.lost) == (E2EStatus.WRONG_SEQUENCE, lost)
    assert result.valid


def test_repeated_frame() -> None:
    rx = E2EReceiver()
    a, b = _frames(2)
    rx.check(FID, a)
    assert rx.check(FID, a).status is E2EStatus.REPEATED
    assert not rx.check(FID, a).valid
    assert rx.check(FID, b).status is E2EStatus.OK  # the repeat did not move the counter


@pytest.mark.parametrize("bit", range(6 * 8))
def test_every_single_bit_flip_is_a_crc_error(bit: int) -> None:
    rx = E2EReceiver()
    a, b = _frames(2)
    rx.check(FID, a)
    corrupted = bytearray(b)
    corrupted[bit // 8] ^= 1 << (bit % 8)
    assert rx.check(FID, bytes(corrupted)).status is E2EStatus.CRC_ERROR
    assert rx.check(FID, b).status is E2EStatus.OK  # the bad frame left the state alone


def test_frame_of_another_id_fails_crc() -> None:
    rx = E2EReceiver()
    assert rx.check(FID + 1, _frames(1)[0]).status is E2EStatus.CRC_ERROR


def test_counter_15_is_invalid() -> None:
    data = bytearray(6)
    data[1] = 15
    data[0] = crc_function(FID, 6)(data)
    data = bytes(data)
    assert E2EReceiver().check(FID, data).status is E2EStatus.CRC_ERROR


def test_timeout_reported_once_then_initial() -> None:
    rx = E2EReceiver(timeout_s=0.01)
    frames = _frames(4)
    rx.check(FID, frames[0], now=1.000)
    assert rx.check_timeout(1.009) == []
    assert rx.check_timeout(1.011) == [FID]
    assert rx.check_timeout(1.020) == []
    assert rx.last(FID).status is E2EStatus.TIMEOUT
    assert rx.check(FID, frames[1], now=1.030).status is E2EStatus.INITIAL
    assert rx.check(FID, frames[2], now=1.031).status is E2EStatus.OK


def test_stale_frame_after_silence_resyncs() -> None:
    rx = E2EReceiver(timeouts={FID: 0.005})
    frames = _frames(3)
    rx.check(FID, frames[0], now=0.0)
    assert rx.check(FID, frames[1], now=0.004).status is E2EStatus.OK
    assert rx.check(FID, frames[2], now=0.100).status is E2EStatus.INITIAL


def test_repeats_do_not_refresh_the_timeout() -> None:
    rx = E2EReceiver(timeout_s=0.01)
    a = _frames(1)[0]
    rx.check(FID, a, now=0.0)
    rx.check(FID, a, now=0.008)  # a babbling repeat of old data
    assert rx.check_timeout(0.012) == [FID]


def test_ids_are_independent() -> None:
    rx = E2EReceiver()
    other = 0x182
    rx.check(FID, _frames(1)[0])
    b = protect(other, bytes(6), 5)
    assert rx.check(other, b).status is E2EStatus.INITIAL
    assert rx.check(FID, _frames(2)[1]).status is E2EStatus.OK


def test_reset_forgets() -> None:
    rx = E2EReceiver()
    a, b = _frames(2)
    rx.check(FID, a)
    rx.reset(FID)
    assert rx.check(FID, b).status is E2EStatus.INITIAL


@pytest.mark.parametrize("data", [b"", b"\x01"])
def test_too_short_raises(data: bytes) -> None:
    with pytest.raises(FrameError, match="0x181"):
        E2EReceiver().check(FID, data)


def test_no_code_is_compiled_for_a_received_length() -> None:
    """A frame of any length the wire allows is checked by plain code (no exec)."""
    import builtins
    import unittest.mock

    with unittest.mock.patch.object(builtins, "exec", side_effect=AssertionError("exec")), \
            unittest.mock.patch.object(builtins, "compile", side_effect=AssertionError("compile")):
        rx = E2EReceiver()
        for n in range(2, 65):
            assert rx.check(0x7F0 + n % 8, bytes(n)).status in set(E2EStatus)


def test_the_crc_of_another_length_is_refused() -> None:
    for make in (crc_function, python_crc_function):  # C: ValueError; Python: struct.error
        with pytest.raises((ValueError, struct.error)):
            make(FID, 6)(bytes(7))
