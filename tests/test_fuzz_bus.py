"""Fuzz the embedded bus server's raw protocol: random records, cut handshakes, huge lengths,
NaN fields, garbage in its FIFO.  It never dies, and two honest nodes on the same channel
lose none of their frames, in order, throughout (issue 13).
"""

from __future__ import annotations

import os
import socket
import struct

import can
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from rig.bus.embedded import direct, wire
from rig.bus.embedded.client import EmbeddedBus, stats

# bounded: each example is one connection and one honest round trip (a few ms)
FUZZ = settings(max_examples=100, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                   st.sampled_from([float("nan"), float("inf"), -1.0, 0.0, 1e300]))


@st.composite
def records(draw) -> bytes:
    """One record: a header with any fields (a length it may not keep to) and some payload."""
    kind = draw(st.sampled_from([wire.FRAME, wire.HELLO, wire.WELCOME, wire.REFUSE, wire.STATS,
                                 wire.JOIN, 0, 7, 255]))
    length = draw(st.one_of(st.integers(0, 70), st.sampled_from([0xFFFF, 60000, 60001])))
    head = wire.HEADER.pack(kind, draw(st.integers(0, 255)), draw(st.integers(0, 255)), length,
                            draw(st.integers(0, 0xFFFFFFFF)), draw(floats), draw(floats))
    payload = draw(st.binary(max_size=min(length, 80)))
    return head + payload


hello = st.builds(lambda flags, rate, data_rate: wire.HEADER.pack(
    wire.HELLO, flags, 0, 0, rate, data_rate, float(wire.VERSION)),
    st.integers(0, 63), st.sampled_from([0, 1_000_000, 500_000]), floats)
sessions = st.tuples(
    st.one_of(st.none(), hello),  # greeted first, so deeper paths see the rest
    st.lists(st.one_of(records(), st.binary(max_size=120)), max_size=12),
    st.sampled_from(["close", "half-close", "cut"]))


class Honest:
    """Two nodes of the channel; each round trip must arrive, in order."""

    def __init__(self, timing: str) -> None:
        self.tx = EmbeddedBus("t", timing=timing, linger=0.3)
        self.rx = EmbeddedBus("t", timing=timing, linger=0.3)
        self.nonce = os.urandom(4)  # tells its frames from the fuzzer's
        self.k = 0

    def round_trip(self) -> None:
        self.k += 1
        self.tx.send(can.Message(arbitration_id=0x123, is_extended_id=False,
                                 data=self.nonce + struct.pack("<I", self.k)))
        while True:
            m = self.rx.recv(10)  # generous: a loaded machine still delivers within this
            assert m is not None, f"honest frame {self.k} lost"
            if bytes(m.data[:4]) == self.nonce and m.arbitration_id == 0x123:
                assert struct.unpack("<I", m.data[4:8])[0] == self.k, "an honest frame lost"
                return

    def close(self) -> None:
        self.tx.shutdown()
        self.rx.shutdown()


def _send(session: tuple) -> None:
    greeting, chunks, ending = session
    sock = wire.connect("t", 5.0)
    try:
        for chunk in ([greeting] if greeting else []) + chunks:
            sock.sendall(chunk)
        if ending == "half-close":
            sock.shutdown(socket.SHUT_WR)
            sock.settimeout(5.0)
            while sock.recv(65536):  # the server's answers, then its close
                pass
        elif ending == "cut":
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    except OSError:
        pass  # the server dropped us for what we sent: that is the point
    finally:
        sock.close()


@pytest.mark.parametrize("timing", ["bitrate", "ideal"])
def test_random_records_never_kill_the_server(rt, timing):
    honest = Honest(timing)
    try:
        pid = wire.server_pid("t")

        @FUZZ
        @given(session=sessions)
        def attack(session):
            _send(session)
            honest.round_trip()
            assert wire.server_pid("t") == pid

        attack()
        st_ = stats("t")
        assert st_["nodes"] == 2 and st_["errors"]["protocol_errors"] > 0
    finally:
        honest.close()


def test_garbage_in_the_servers_fifo_never_kills_it(rt):
    """Records no sender writes (bad kinds, lengths, flags, NaN times) in its counting FIFO."""
    honest = Honest("ideal")
    try:
        pid = wire.server_pid("t")
        port = honest.tx._direct
        server_fifo = None
        for i in range(direct.MAX_NODES):
            off = direct.HEAD.size + i * direct.SLOT.size
            state, _pid, tok = direct.SLOT.unpack_from(port._map, off)
            if state == direct._COUNTER:
                server_fifo = os.open(direct.fifo_dir("t") / f"{tok:016x}",
                                      os.O_WRONLY | os.O_NONBLOCK)
        assert server_fifo is not None

        @FUZZ
        @given(garbage=st.lists(st.one_of(records(), st.binary(max_size=120)), max_size=8))
        def attack(garbage):
            for chunk in garbage:
                if chunk:
                    try:
                        os.write(server_fifo, chunk[:4096])
                    except BlockingIOError:
                        pass
            honest.round_trip()
            st_ = stats("t")  # the server reads its FIFO for this
            assert st_["server_pid"] == pid

        try:
            attack()
        finally:
            os.close(server_fifo)
    finally:
        honest.close()
