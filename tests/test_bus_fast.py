"""The embedded bus's per-frame path in C (rig.bus.embedded._fast) against the Python one."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import time

import can
import pytest
from hypothesis import given, settings, strategies as st

from rig.bus.embedded import direct, messages, wire
from rig.bus.embedded.client import EmbeddedBus
from rig.errors import FrameError

pytestmark = pytest.mark.skipif(not direct.available(), reason="no named pipes here")


def _fast():
    return pytest.importorskip("rig.bus.embedded._fast",
                               reason="the C per-frame path is not built (no compiler at install)")


def test_the_c_path_is_built_where_a_compiler_is():
    """pip builds it wherever there is a C compiler; a silent fallback would hide a slow bus."""
    if not (shutil.which("cc") or shutil.which("gcc")):
        pytest.skip("no C compiler here: the Python path serves")
    from rig.bus.embedded import _fast  # noqa: F401  (ImportError: not built)

    assert messages.c_parser() is not None  # and it accepts this python-can's Message


RECORDS = [  # (flags, dlc, arbitration_id, payload)
    (0, 8, 0x123, bytes(range(8))),
    (0, 0, 0x7FF, b""),
    (wire.EXT, 3, 0x1ABCDEF, b"abc"),
    (wire.RTR, 4, 0x10, b""),
    (wire.EXT | wire.RTR, 8, 0x1FFFFFFF, b""),
    (wire.FD | wire.BRS, 12, 0x55, bytes(12)),
    (wire.FD | wire.ESI | wire.EXT, 64, 0x1234, bytes(range(64))),
    (wire.OWN, 1, 0x1, b"\xff"),
]
FIELDS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame",
          "channel", "dlc", "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator",
          "sof_timestamp")


@pytest.mark.parametrize("flags,dlc,aid,payload", RECORDS)
def test_c_messages_are_what_can_message_builds(flags, dlc, aid, payload):
    parse = _fast().Parser(messages.EmbeddedMessage)
    rec = wire.HEADER.pack(wire.FRAME, flags, dlc, len(payload), aid, 12.5, 12.75) + payload
    msgs, used = parse("rig0", rec)
    want = messages.from_record("rig0", flags, dlc, aid, 12.5, 12.75, payload)  # via __init__
    assert used == len(rec) and len(msgs) == 1
    got = msgs[0]
    assert type(got) is messages.EmbeddedMessage
    assert [(f, getattr(got, f)) for f in FIELDS] == [(f, getattr(want, f)) for f in FIELDS]
    assert [type(getattr(got, f)) for f in FIELDS] == [type(getattr(want, f)) for f in FIELDS]
    assert got.equals(want, timestamp_delta=0)


def test_the_parser_leaves_a_cut_record_and_skips_other_kinds():
    """Another kind is a bad record: skipped to the next byte that can start a frame."""
    one = wire.HEADER.pack(wire.FRAME, 0, 2, 2, 0x10, 1.0, 1.0) + b"\x01\x02"
    other = wire.HEADER.pack(wire.STATS, 0, 0, 2, 0, 0.0, 0.0) + b"{}"  # no byte 0x01 in it
    stream = one + other + one
    for cut in range(len(stream) + 1):
        parse = _fast().Parser(messages.EmbeddedMessage)
        msgs, used = parse("t", stream[:cut])
        if cut < len(one):
            want = 0
        elif cut < len(one) + wire.HEADER.size:
            want = len(one)  # the other record's header is not whole yet
        elif cut < len(stream):
            want = min(cut, len(one + other))  # skipped to the next 0x01; the last frame is cut
        else:
            want = len(stream)
        assert used == want
        assert len(msgs) == (cut >= len(one)) + (cut == len(stream))
        assert parse.bad_records == (cut >= len(one) + wire.HEADER.size)


def test_the_parser_adds_its_offset_to_both_times():
    parse = _fast().Parser(messages.EmbeddedMessage, 1.7e9)
    msgs, _ = parse("t", wire.HEADER.pack(wire.FRAME, 0, 0, 0, 0x10, 2.0, 2.5))
    assert (msgs[0].sof_timestamp, msgs[0].timestamp) == (2.0 + 1.7e9, 2.5 + 1.7e9)
    assert parse.offset == 1.7e9


class _ExtraField(messages.EmbeddedMessage):
    __slots__ = ("extra",)


class _WithDict(messages.EmbeddedMessage):
    pass


@pytest.mark.parametrize("cls,words", [
    (_ExtraField, "other fields"),
    (_WithDict, "other fields"),
    (can.Message, "other fields"),  # no sof_timestamp
])
def test_the_parser_refuses_a_message_class_it_cannot_fill(cls, words):
    with pytest.raises(ValueError, match=words):
        _fast().Parser(cls)


def test_the_parser_is_not_used_for_a_message_class_it_cannot_fill(monkeypatch):
    """A python-can whose Message has other fields: messages come from its __init__."""
    fast = _fast()

    def refuse(cls):
        raise ValueError("other fields")

    monkeypatch.setattr(fast, "Parser", refuse)
    messages._parser_fits.cache_clear()
    try:
        assert messages.c_parser() is None
    finally:
        messages._parser_fits.cache_clear()


def _pair(timing: str = "ideal", **rx_args):
    channel = "t" if timing == "ideal" else f"t{timing}"  # a server per timing
    tx = EmbeddedBus(channel, timing=timing, linger=0.3, receive_own_messages=True)
    rx = EmbeddedBus(channel, timing=timing, linger=0.3, **rx_args)
    return tx, rx


def _raw_records(bus: EmbeddedBus) -> list[tuple]:
    """What waits in a node's FIFO, as records, read around its parser."""
    data = os.read(bus._direct.fileno(), 1 << 16)
    records, used, bad, _ = messages.split_frames(data)
    assert used == len(data) and not bad
    return [(wire.FRAME, *r) for r in records]


@pytest.mark.parametrize("timing", ["ideal", "bitrate"])
def test_both_paths_write_the_same_records(nodes, per_frame_path, timing):
    """The C sender's records are the Python path's, byte for byte, times rising (in bitrate
    timing stamped under the lock, strictly after the last)."""
    tx, rx = _pair(timing)
    try:
        assert (tx._sender is not None) == (per_frame_path == "c")
        frames = [(0x100, b"\x01" * 8), (0x7FF, b""), (0x001, b"\xaa\xbb\xcc")]
        t0 = time.monotonic()
        for aid, data in frames:
            tx.send(can.Message(arbitration_id=aid, is_extended_id=False, data=data))
        t1 = time.monotonic()
        got = _raw_records(rx)
        own = _raw_records(tx)
        times = [r[4] for r in got]
        assert t0 <= times[0] < times[1] < times[2] <= t1
        for records, flags in ((got, 0), (own, wire.OWN)):
            for (aid, data), (kind, fl, dlc, ident, t_sof, t_eof, payload) in zip(frames, records):
                assert wire.HEADER.pack(kind, fl, dlc, len(payload), ident, t_sof, t_eof) + \
                    payload == wire.HEADER.pack(wire.FRAME, flags, len(data), len(data), aid,
                                                t_sof, t_sof) + data
        assert [r[4] for r in own] == times  # the own copy sits at its place in the order
    finally:
        tx.shutdown()
        rx.shutdown()


@pytest.mark.parametrize("fields", [
    dict(arbitration_id=0x100, is_extended_id=True, data=b"\x01"),
    dict(arbitration_id=0x100, is_extended_id=False, is_remote_frame=True, dlc=2),
    dict(arbitration_id=0x100, is_extended_id=False, is_fd=True, data=bytes(12)),
    dict(arbitration_id=0x100, is_extended_id=False, data=(1, 2, 3)),  # set after: not bytes
    dict(arbitration_id=0x100, is_extended_id=False, data=b"\x01\x02", dlc=1),
    dict(arbitration_id=0x100, is_extended_id=False, is_error_frame=True),
    dict(arbitration_id=0x800, is_extended_id=False, data=b""),
])
def test_the_sender_leaves_every_other_frame_to_python(nodes, fields):
    """False, nothing written: the Python path sends it, or says what is wrong with it."""
    _fast()
    tx = EmbeddedBus("t", timing="ideal", fd=True, linger=0.3)
    rx = EmbeddedBus("t", timing="ideal", linger=0.3)
    try:
        msg = can.Message(check=False, **{k: v for k, v in fields.items() if k != "data"})
        if "data" in fields:
            msg.data, msg.dlc = fields["data"], fields.get("dlc", len(fields["data"]))
        assert tx._sender(msg) is False
        assert rx.recv(0.05) is None
        try:
            tx.send(msg)
        except FrameError:
            return  # refused by the Python path's checks (test_bus_embedded: their words)
        got = rx.recv(2)
        assert (got.arbitration_id, got.is_extended_id, got.is_remote_frame, got.is_fd) == \
            (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_fd)
        assert bytes(got.data) == (b"" if msg.is_remote_frame else bytes(msg.data))
    finally:
        tx.shutdown()
        rx.shutdown()


def test_a_new_member_sends_the_sender_to_python_once(nodes):
    """A join changes the member table: the C sender declines until Python re-read it."""
    _fast()
    tx, rx = _pair()
    late = None
    try:
        msg = can.Message(arbitration_id=0x42, is_extended_id=False, data=b"\x07")
        assert tx._sender(msg) is False  # tx has not read the table with rx in it yet
        tx.send(msg)  # the Python path: refreshes, tells the sender
        assert tx._sender(msg) is True
        late = EmbeddedBus("t", timing="ideal", linger=0.3)
        assert tx._sender(msg) is False  # the late node joined: the table changed
        tx.send(msg)
        assert tx._sender(msg) is True
        assert [rx.recv(1).data for _ in range(4)] == [bytearray(b"\x07")] * 4
        assert [late.recv(1).data for _ in range(2)] == [bytearray(b"\x07")] * 2
        assert late.recv(0.05) is None
    finally:
        for bus in (tx, rx, late):
            if bus is not None:
                bus.shutdown()


def test_the_sender_counts_a_full_fifo_and_reports_a_dead_one(nodes):
    """EAGAIN is that reader's overrun, counted in its slot, no wait; EPIPE comes back as
    (time, [(index, errno)]) with the bus lock held: Python finishes."""
    import errno
    import fcntl

    _fast()
    tx, rx = _pair()
    try:
        msg = can.Message(arbitration_id=0x42, is_extended_id=False, data=b"\x07")
        tx.send(msg)  # the table is read
        rx.recv(1)
        port = tx._direct
        peers, slots = port._peer_fds, tuple(port._slots[t] for t in port._peers)
        spare = next(i for i in range(direct.MAX_NODES) if i not in slots + (port.slot,))
        counted = direct.OVERRUNS_AT + spare * direct.OVERRUN.size
        full_r, full_w = os.pipe()
        os.set_blocking(full_w, False)
        try:
            while True:
                os.write(full_w, bytes(4096))
        except BlockingIOError:
            pass
        before = port.counters()[1]
        tx._sender.set_peers(peers + (full_w,), port._generation, slots + (spare,))
        assert tx._sender(msg) is True  # done: the full one lost it, no one waited
        assert direct.OVERRUN.unpack_from(port._map, counted)[0] == 1
        assert port.counters()[1] == before + 1
        assert rx.recv(1).data == bytearray(b"\x07")
        os.close(full_r)  # now a dead reader
        got = tx._sender(msg)
        assert got[1] == [(len(peers), errno.EPIPE)]
        assert isinstance(got[0], float)
        other = os.open(direct.bus_file("t"), os.O_RDWR)
        try:
            with pytest.raises(BlockingIOError):  # the lock is still held by tx
                fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
            fcntl.flock(port._busfd, fcntl.LOCK_UN)
            fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)  # free now
            fcntl.flock(other, fcntl.LOCK_UN)
        finally:
            os.close(other)
        assert rx.recv(1).data == bytearray(b"\x07")  # the others had it before
        tx._sender.set_peers(peers, port._generation, slots)
        os.close(full_w)
    finally:
        tx.shutdown()
        rx.shutdown()


def _receiver(fast):
    r, w = os.pipe()
    a, b = socket.socketpair()
    parse = fast.Parser(messages.EmbeddedMessage)
    return fast.Receiver(r, a.fileno(), parse, "t"), (r, w, a, b)


def _close(ends):
    r, w, a, b = ends
    os.close(r)
    os.close(w)
    a.close()
    b.close()


def test_the_receiver_sleeps_to_its_timeout_reads_and_tells_the_socket_apart():
    fast = _fast()
    receive, ends = _receiver(fast)
    r, w, a, b = ends
    rec = _record_bytes(0x10, b"\x01\x02")
    try:
        t0 = time.monotonic()
        assert receive(0.05) is None
        assert 0.045 <= time.monotonic() - t0 < 1.0
        assert receive(0) is None and receive(-1.0) is None
        os.write(w, rec + rec)
        got = receive(None)
        assert [(m.arbitration_id, bytes(m.data), m.channel) for m in got] == \
            [(0x10, b"\x01\x02", "t")] * 2
        os.write(w, rec[:7])  # a record cut by the read: it waits inside for the rest
        assert receive(0.05) is None  # and no empty list comes out
        os.write(w, rec[7:] + rec[:20])
        assert [m.arbitration_id for m in receive(1.0)] == [0x10]
        os.write(w, rec[20:])
        assert [m.arbitration_id for m in receive(1.0)] == [0x10]
        b.send(b"x")
        assert receive(1.0) is False  # only the socket
    finally:
        _close(ends)


def _record_bytes(aid: int, data: bytes) -> bytes:
    return wire.HEADER.pack(wire.FRAME, 0, len(data), len(data), aid, 1.0, 1.0) + data


def test_the_receiver_runs_signal_handlers_and_lets_their_exception_out():
    fast = _fast()
    receive, ends = _receiver(fast)
    calls = []

    class Stop(Exception):
        pass

    def handler(signum, frame):
        calls.append(signum)
        if len(calls) == 2:
            raise Stop

    old = signal.signal(signal.SIGALRM, handler)
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.02, 0.02)
        t0 = time.monotonic()
        with pytest.raises(Stop):
            receive(None)  # no limit: only the second handler ends it
        assert len(calls) == 2 and time.monotonic() - t0 >= 0.035
        signal.setitimer(signal.ITIMER_REAL, 0.01)
        t0 = time.monotonic()
        assert receive(0.1) is None  # a handler that returns: the wait goes on
        assert time.monotonic() - t0 >= 0.095
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        _close(ends)


@pytest.mark.parametrize("cls", [messages.EmbeddedMessage, can.Message])
def test_the_sender_reads_a_message_of_either_class_from_its_slots(nodes, cls):
    """can.Message and EmbeddedMessage objects (a received one sent on) go the C way."""
    _fast()
    tx, rx = _pair()
    try:
        tx.send(can.Message(arbitration_id=1, is_extended_id=False))  # the table is read
        rx.recv(1)
        msg = messages.from_record("t", 0, 2, 0x33, 0.0, 0.0, b"\x05\x06") \
            if cls is messages.EmbeddedMessage else \
            can.Message(arbitration_id=0x33, is_extended_id=False, data=b"\x05\x06")
        assert type(msg) is cls
        assert tx._sender(msg) is True
        got = rx.recv(1)
        assert (got.arbitration_id, bytes(got.data), got.dlc) == (0x33, b"\x05\x06", 2)
        del msg.data  # a slot left empty: the Python path raises what python-can would
        assert tx._sender(msg) is False
        with pytest.raises(AttributeError):
            tx.send(msg)
    finally:
        tx.shutdown()
        rx.shutdown()


_plain = st.tuples(st.just(wire.FRAME), st.just(0), st.integers(0, 8), st.integers(0, 0x7FF),
                   st.floats(0, 1e4), st.floats(0, 1.0)).map(
    lambda r: (*r[:4], r[4], r[4] + r[5], bytes(r[2])))  # valid: a fair share of frames
_any = st.tuples(
    st.sampled_from([wire.FRAME, wire.FRAME, wire.FRAME, wire.STATS, 99]),
    st.integers(0, 63), st.integers(0, 255), st.integers(0, 0xFFFFFFFF),
    st.floats(), st.floats(), st.binary(max_size=80))
_records = st.lists(st.one_of(_plain, _any, st.binary(max_size=30).map(lambda b: (b,))),
                    max_size=8)


def _pack(record: tuple) -> bytes:
    if len(record) == 1:
        return record[0]  # junk between records
    kind, flags, dlc, aid, t1, t2, p = record
    return wire.HEADER.pack(kind, flags, dlc, len(p), aid, t1, t2) + p


@settings(max_examples=300, deadline=None)
@given(records=_records, cuts=st.lists(st.integers(0, 600), max_size=4), junk=st.binary(max_size=40))
def test_the_c_parser_reads_any_stream_as_the_python_one(records, cuts, junk):
    """Any records (any kind, flags, DLC, ID, times incl. NaN, payload), junk between and at
    the end, cut anywhere: the same messages, the same bytes left, the same bad records."""
    parse = _fast().Parser(messages.EmbeddedMessage)
    stream = b"".join(map(_pack, records)) + junk
    pieces, last = [], 0
    for cut in sorted(c % (len(stream) + 1) for c in cuts) + [len(stream)]:
        pieces.append(stream[last:cut])
        last = cut
    c_buf, c_msgs = bytearray(), []
    py_buf, py_msgs, py_bad, skipping = bytearray(), [], 0, False
    for piece in pieces:
        c_buf += piece
        msgs, used = parse("t", c_buf)
        del c_buf[:used]
        c_msgs += msgs
        py_buf += piece
        recs, used, bad, skipping = messages.split_frames(py_buf, skipping)
        del py_buf[:used]
        py_bad += bad
        py_msgs += [messages.from_record("t", *r) for r in recs]
    assert c_buf == py_buf
    assert parse.bad_records == py_bad
    assert [[getattr(m, f) for f in FIELDS] for m in c_msgs] == \
        [[getattr(m, f) for f in FIELDS] for m in py_msgs]
    whole, _, whole_bad, _ = messages.split_frames(stream)  # the cuts change nothing
    assert len(whole) == len(py_msgs) and whole_bad == py_bad


_RUN_BYTES = (0x00, 0xFF, 0x0F, 0xAA)  # constant bytes make long runs: stuffing and its carry


def _bits_agree(extended: bool, remote: bool, aid: int, data: bytes, dlc: int) -> None:
    from rig.bus.bitlen import frame_bits
    aid &= 0x1FFFFFFF if extended else 0x7FF
    dlc = dlc if remote else len(data)
    assert _fast().classic_bits(aid, extended, remote, dlc, data) == \
        frame_bits(aid, data, extended=extended, remote=remote, dlc=dlc).nominal, \
        (hex(aid), extended, remote, dlc, data.hex())


@settings(max_examples=300, deadline=None)
@given(extended=st.booleans(), remote=st.booleans(), aid=st.integers(0, 0x1FFFFFFF),
       data=st.lists(st.sampled_from(_RUN_BYTES) | st.integers(0, 255), max_size=8).map(bytes),
       dlc=st.integers(0, 8))
def test_the_c_bit_count_is_the_python_one(extended, remote, aid, data, dlc):
    """classic_bits (the bitrate timeline's per-frame count) against bitlen.frame_bits."""
    _bits_agree(extended, remote, aid, data, dlc)


def test_the_c_bit_count_is_the_python_one_over_many_frames():
    """The same comparison over 30,000 frames of the same mix, seeded: the volume, at ~11 us a
    frame, that the property test above would spend ~4 ms of example generation per frame on."""
    import random
    rng = random.Random(20261225)
    for _ in range(30_000):
        data = bytes(rng.choice(_RUN_BYTES) if rng.random() < 0.5 else rng.randrange(256)
                     for _ in range(rng.randrange(9)))
        _bits_agree(rng.random() < 0.5, rng.random() < 0.5, rng.getrandbits(29), data, rng.randrange(9))


def test_the_c_bit_count_refuses_what_is_no_classic_frame():
    with pytest.raises(ValueError):
        _fast().classic_bits(0x800, False, False, 0, b"")  # an 11-bit ID past 0x7FF
    with pytest.raises(ValueError):
        _fast().classic_bits(0x100, False, False, 9, bytes(9))


def test_the_built_module_is_of_this_source(monkeypatch):
    fast = _fast()
    monkeypatch.delenv(wire.PURE_ENV, raising=False)
    assert fast.API == wire.FAST_API and wire.fast_module() is fast


def test_a_module_built_from_another_source_is_not_used(monkeypatch):
    """A source tree updated without a reinstall keeps the old .so: its Python path runs instead of
    a C module that lacks what this source asks of it, and a warning says how to rebuild."""
    import sys
    import types
    stale = types.ModuleType("rig.bus.embedded._fast")
    stale.__file__ = "/somewhere/_fast.so"
    monkeypatch.setitem(sys.modules, "rig.bus.embedded._fast", stale)
    monkeypatch.setattr(sys.modules["rig.bus.embedded"], "_fast", stale, raising=False)
    monkeypatch.delenv(wire.PURE_ENV, raising=False)
    wire._warn_stale.cache_clear()
    with pytest.warns(RuntimeWarning, match=r"_fast.so was built from another version .*reinstall hilrig"):
        assert wire.fast_module() is None
