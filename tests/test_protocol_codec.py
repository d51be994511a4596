"""Compiled codecs against cantools: same bytes, same values, saturation, errors."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rig.errors import FrameError, RangeError, RigError
from rig.protocol import DEVICES, compile_protocol, dbc_path, e2e_crc, load_protocol

CODECS = [(dev, c.name) for dev in DEVICES for c in load_protocol(dev).codecs]


def _pair(device: str, name: str):
    proto = compile_protocol(device)
    return proto.by_name(name), proto.database.get_message_by_name(name)


def _signal_values(message) -> st.SearchStrategy[dict]:
    """Random physical values across each signal's DBC range."""
    fields = {}
    for sig in message.signals:
        if sig.conversion.scale == 1 and sig.conversion.offset == 0:
            fields[sig.name] = st.integers(int(sig.minimum), int(sig.maximum))
        else:
            fields[sig.name] = st.floats(sig.minimum, sig.maximum, allow_nan=False)
    return st.fixed_dictionaries(fields)


def _lsb(message, name: str) -> float:
    return message.get_signal_by_name(name).conversion.scale


def _cantools_bytes(codec, message, values: dict) -> bytes:
    """cantools' bytes, with the E2E CRC (computed over cantools' own payload)."""
    data = bytearray(message.encode({**values, **({"CRC": 0} if codec.e2e else {})}, strict=True))
    if codec.e2e:
        data[0] = e2e_crc(codec.frame_id, bytes(data))
    return bytes(data)


@pytest.mark.parametrize("device,name", CODECS)
def test_bytes_and_values_match_cantools(device: str, name: str) -> None:
    codec, message = _pair(device, name)

    @settings(max_examples=150, deadline=None)
    @given(_signal_values(message))
    def check(values: dict) -> None:
        ours = codec.encode(values)
        assert ours == _cantools_bytes(codec, message, values)
        decoded = codec.decode(ours)
        theirs = message.decode(ours, decode_choices=False)
        assert set(decoded) == set(theirs)
        for sig, x in theirs.items():
            assert abs(decoded[sig] - x) <= _lsb(message, sig)
            if not (codec.e2e and sig == "CRC"):  # the CRC is computed, not taken
                assert abs(decoded[sig] - values[sig]) <= 0.5 * _lsb(message, sig) * (1 + 1e-9)

    check()
    assert codec.saturations == 0


@pytest.mark.parametrize("device,name", CODECS)
def test_decode_of_any_payload_matches_cantools(device: str, name: str) -> None:
    codec, message = _pair(device, name)

    @settings(max_examples=100, deadline=None)
    @given(st.binary(min_size=codec.length, max_size=codec.length))
    def check(data: bytes) -> None:
        ours = codec.decode(data)
        for sig, x in message.decode(data, decode_choices=False).items():
            assert abs(ours[sig] - x) <= _lsb(message, sig)

    check()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("delta", [-1, 1])
def test_out_of_range_saturates_and_counts(device: str, delta: int) -> None:
    proto = compile_protocol(device)
    codec = proto.command
    name = next(s for s in codec.signal_names if s not in ("CRC", "Counter", "Enable", "ResetFault"))
    lo, hi = codec.ranges[name]
    beyond = (hi + (hi - lo)) if delta > 0 else (lo - (hi - lo))
    out = codec.decode(codec.encode({name: beyond}, counter=0))
    assert out[name] == pytest.approx(hi if delta > 0 else lo, abs=_lsb(
        proto.database.get_message_by_name(codec.name), name))
    assert codec.saturations == 1 and codec.saturated[name] == 1
    codec.encode({name: math.inf * delta}, counter=1)
    assert codec.saturations == 2
    codec.encode({name: (lo + hi) / 2}, counter=2)
    assert codec.saturations == 2


@pytest.mark.parametrize("device", DEVICES)
def test_strict_raises_range_error_naming_frame_signal_value(device: str) -> None:
    codec = compile_protocol(device, strict=True).command
    name = codec.signal_names[-1]
    hi = codec.ranges[name][1]
    with pytest.raises(RangeError) as err:
        codec.encode({name: hi * 3 + 1}, counter=0)
    text = str(err.value)
    assert f"0x{codec.frame_id:03X}" in text and name in text and repr(hi * 3 + 1) in text
    assert err.value.frame_id == codec.frame_id
    assert codec.saturations == 0


@pytest.mark.parametrize("strict", [False, True])
@pytest.mark.parametrize("bad", [math.nan, None, "0.5"])
def test_nan_and_non_numbers_never_encode(strict: bool, bad) -> None:
    codec = compile_protocol("hydraulic", strict=strict).command
    with pytest.raises(RangeError, match="0x201"):
        codec.encode({"SpoolCmd": bad}, counter=0)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("role", ["sensors", "command", "status", "heartbeat", "emcy", "nmt"])
@pytest.mark.parametrize("change", [-1, 1])
def test_wrong_dlc_raises_frame_error_naming_id(device: str, role: str, change: int) -> None:
    codec = getattr(load_protocol(device), role)
    data = codec.encode({}, counter=0)
    bad = data[:-1] if change < 0 else data + b"\x00"
    with pytest.raises(FrameError, match=f"0x{codec.frame_id:03X}") as err:
        codec.decode(bad)
    assert err.value.frame_id == codec.frame_id


def test_unknown_signal_name_is_an_error() -> None:
    codec = load_protocol("hydraulic").command
    with pytest.raises(FrameError, match="SpolCmd"):
        codec.encode({"SpolCmd": 0.3, "Enable": 1}, counter=0)


@pytest.mark.parametrize("device", DEVICES)
def test_missing_signals_default_to_zero(device: str) -> None:
    codec = load_protocol(device).command
    values = codec.decode(codec.encode({"Enable": 1}, counter=7))
    assert values["Enable"] == 1 and values["Counter"] == 7
    assert all(values[s] == 0 for s in codec.signal_names if s not in ("CRC", "Counter", "Enable"))


@pytest.mark.parametrize("k", [0, 1, 14, 15, 16, 1000, 123457])
def test_counter_is_tick_modulo_15(k: int) -> None:
    codec = load_protocol("gyro").sensors
    values = codec.decode(codec.encode({"PosX": 0.5}, counter=k))
    assert values["Counter"] == k % 15


def test_decoded_frame_encodes_to_itself() -> None:
    codec = load_protocol("electrostatic").sensors
    data = codec.encode({"Gap": 2e-6, "Velocity": -0.1}, counter=4)
    assert codec.encode(codec.decode(data)) == data


def test_errors_are_rig_errors() -> None:
    assert issubclass(RangeError, FrameError) and issubclass(FrameError, RigError)


def test_encode_flagged_reports_this_call() -> None:
    codec = compile_protocol("gyro").command
    assert codec.encode_flagged({"ForceX": 1e6, "ForceY": -1e6}, counter=0)[1] == 2
    data, n = codec.encode_flagged({"ForceX": 10.0}, counter=1)
    assert n == 0 and codec.decode(data)["ForceX"] == pytest.approx(10.0)
    assert codec.saturated == {"ForceX": 1, "ForceY": 1}
    codec.reset_saturations()
    assert codec.saturations == 0 and not codec.saturated


# -- the common case in C (rig/protocol/_codec.c) against the Python codec, the reference --------

def _twins(device: str, name: str):
    """The same message compiled with its common case in C and all in Python."""
    from rig.protocol.codec import Codec

    proto = compile_protocol(device)
    message = proto.database.get_message_by_name(name)
    fid = proto.by_name(name).frame_id
    c, py = Codec(message, fid), Codec(message, fid, compiled=False)
    if not c.compiled:
        pytest.skip("rig.protocol._codec is not built here (no C compiler at install)")
    assert not py.compiled
    return c, py, message


def _outcome(f, *args):
    """What a call gives: its value, or its exception's type and text."""
    try:
        return f(*args)
    except Exception as exc:  # noqa: BLE001 - the exception is what is compared
        return type(exc), str(exc)


def _wild_values(message) -> st.SearchStrategy[dict]:
    """Values a caller may pass: in and beyond each range, ints, bools, NaN, infinities, None,
    strings, unknown keys, missing keys."""
    number = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-2**70, 2**70),
                       st.booleans(), st.none(), st.just("0.5"))
    names = [s.name for s in message.signals]
    in_range = {s.name: st.floats(s.minimum, s.maximum) for s in message.signals}
    known = st.fixed_dictionaries({}, optional={n: st.one_of(in_range[n], number) for n in names})
    return st.one_of(known, st.builds(lambda d, k, v: {**d, k: v}, known, st.sampled_from(["Nope", 7]),
                                      number))


def _wild_sample(rng, message) -> dict:
    """One caller's values from a seeded generator, the mix of :func:`_wild_values` with the
    edges a property search would look for: each range's ends and just past them, +-0, NaN,
    the infinities, ints at 2^53, 2^63 and 2^64, bools, None, a string, an unknown key."""
    def number(sig):
        lo, hi = float(sig.minimum), float(sig.maximum)
        lsb = float(sig.conversion.scale)
        pick = rng.randrange(12)
        if pick < 4:
            return rng.uniform(lo, hi)
        if pick == 4:
            return rng.choice([lo, hi, lo - lsb / 2, hi + lsb / 2, math.nextafter(hi, math.inf),
                               math.nextafter(lo, -math.inf)])
        if pick == 5:
            return rng.choice([0.0, -0.0, math.nan, math.inf, -math.inf, 5e-324, 1.7976931348623157e308])
        if pick == 6:
            return rng.choice([2**53 + 1, 2**63, -2**63 - 1, 2**64, -2**70, rng.randint(-2**70, 2**70)])
        if pick == 7:
            return rng.randint(int(lo) - 2, int(hi) + 2)
        if pick == 8:
            return rng.choice([True, False, None, "0.5"])
        return rng.uniform(-1e6, 1e6) * rng.choice([1e-12, 1.0, 1e6])
    out = {sig.name: number(sig) for sig in message.signals if rng.random() < 0.7}
    if rng.random() < 0.1:
        out[rng.choice(["Nope", 7])] = rng.choice([1.0, None, math.nan])
    return out


@pytest.mark.parametrize("device,name", CODECS)
def test_c_codec_gives_the_python_codecs_bytes_errors_and_counts(device: str, name: str) -> None:
    c, py, message = _twins(device, name)
    counters = st.one_of(st.none(), st.integers(-2**65, 2**65), st.booleans(), st.just(3.0))

    def same(values: dict, counter) -> None:
        assert _outcome(c.encode, values, counter) == _outcome(py.encode, values, counter), (values, counter)
        assert (c.saturations, dict(c.saturated)) == (py.saturations, dict(py.saturated))

    @settings(max_examples=60, deadline=None)
    @given(_wild_values(message), counters)
    def check(values: dict, counter) -> None:
        same(values, counter)

    check()
    # the volume from a seeded generator: ~50 us a case against ~4 ms of property-example generation
    rng = random.Random(f"{device}/{name}")
    for _ in range(3000):
        counter = rng.choice([None, True, False, 3.0, rng.randint(-2**65, 2**65), rng.randrange(16)])
        same(_wild_sample(rng, message), counter)


@pytest.mark.parametrize("device,name", CODECS)
def test_c_codec_decodes_any_payload_as_the_python_one(device: str, name: str) -> None:
    c, py, _message = _twins(device, name)

    def same(payload) -> None:
        got, want = _outcome(c.decode, payload), _outcome(py.decode, payload)
        assert got == want, payload
        if isinstance(want, dict):  # the same types too: a raw signal stays an int
            assert [type(v) for v in got.values()] == [type(v) for v in want.values()]

    @settings(max_examples=50, deadline=None)
    @given(st.binary(min_size=0, max_size=9), st.booleans())
    def check(data: bytes, as_bytearray: bool) -> None:
        same(bytearray(data) if as_bytearray else data)

    check()
    rng = random.Random(f"{device}/{name}")
    for _ in range(3000):  # mostly the frame's own length, constant bytes among them
        size = c.length if rng.random() < 0.8 else rng.randrange(10)
        data = bytes(rng.choice([0x00, 0xFF, 0x80, 0x7F]) if rng.random() < 0.3 else rng.randrange(256)
                     for _ in range(size))
        same(bytearray(data) if rng.random() < 0.5 else data)


def test_a_c_layout_one_bit_off_is_told_apart() -> None:
    """The comparison can fail: the sensor frame's layout with one signal a bit higher."""
    from rig.protocol import _codec, e2e

    c, py, message = _twins("hydraulic", "HYD_Sensors")
    sig = next(s for s in message.signals if s.name not in ("CRC", "Counter"))
    lo, hi = py.ranges[sig.name]
    rows = [(s.name, s.start + (s.name == sig.name), (1 << s.length) - 1, float(s.conversion.scale),
             float(s.conversion.offset), *map(float, py.ranges[s.name]), 0.0)
            for s in message.signals if s.name not in ("CRC", "Counter")]
    table, state, xorout = e2e.crc_parameters(py.frame_id)
    off = _codec.Layout(py.length, rows, [], frozenset(py.signal_names), "Counter", e2e.COUNTER_MODULUS,
                        table, state, xorout)
    values = {sig.name: lo + 0.3 * (hi - lo)}
    assert c.encode(values, 1) == py.encode(values, 1)
    assert off.encode(values, 1) != py.encode(values, 1)


def test_every_board_frame_is_compiled_where_the_extension_is_built() -> None:
    pytest.importorskip("rig.protocol._codec", reason="not built here (no C compiler at install)")
    assert all(c.compiled for dev in DEVICES for c in compile_protocol(dev).codecs)


@pytest.mark.parametrize("device, name", CODECS)
def test_can_exceed_names_exactly_the_signals_whose_bits_leave_their_range(device, name):
    # the board range-checks only these after decoding: every other signal must decode in range
    import cantools

    codec = next(c for c in load_protocol(device).codecs if c.name == name)
    msg = cantools.database.load_file(str(dbc_path(device))).get_message_by_name(name)
    for sig in msg.signals:
        lo, hi = codec.ranges[sig.name]
        ends = ((-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed
                else (0, (1 << sig.length) - 1))
        values = [raw * sig.conversion.scale + sig.conversion.offset for raw in ends]
        outside = any(not lo <= v <= hi for v in values)
        assert (sig.name in codec.can_exceed) == outside, (name, sig.name, values, (lo, hi))


def test_a_compiled_codec_is_freed_and_takes_its_arguments_as_the_python_one() -> None:
    # the C layout calls the Python codec outside the common case: a reference cycle that the
    # garbage collector must be able to break, or every codec built would stay
    import gc
    import weakref

    import cantools
    from rig.protocol.codec import Codec

    msg = cantools.database.load_file(str(dbc_path("gyro"))).get_message_by_name("GYR_Command")
    refs = [weakref.ref(Codec(msg, 0x202)) for _ in range(20)]
    gc.collect()
    assert not any(r() is not None for r in refs)
    fast, slow = Codec(msg, 0x202), Codec(msg, 0x202, compiled=False)
    if not fast.compiled:
        pytest.skip("the C codec is not built here (no compiler at install)")
    for codec in (fast, slow):
        assert codec.encode({"ForceX": 1.0}, counter=3) == codec.encode({"ForceX": 1.0}, 3) \
            == slow.encode({"ForceX": 1.0}, counter=3)
        with pytest.raises(TypeError):
            codec.encode({"ForceX": 1.0}, countr=3)
        with pytest.raises(FrameError, match="DLC 3 but 6 expected"):
            codec.decode(bytes(3))
