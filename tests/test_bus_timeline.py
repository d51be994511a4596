"""The bitrate timeline as a pure function, and bitrate frames going node to node."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import can
import pytest

from rig.bus.bitlen import frame_bits
from rig.bus.embedded import direct, wire
from rig.bus.embedded.client import EmbeddedBus, stats
from rig.bus.embedded.timeline import TX_QUEUE_LIMIT, Timeline, View

from conftest import ROOT, std, wait_bus

BITRATE = 1000  # slow: a frame of 8 bytes holds the bus ~0.13 s


def _rec(aid: int, data: bytes = b"", flags: int = 0) -> tuple[int, int, int, bytes]:
    return (flags, len(data), aid, data)


def _dur(rec: tuple[int, int, int, bytes]) -> float:
    flags, dlc, aid, data = rec
    return frame_bits(aid, data, extended=bool(flags & wire.EXT),
                      remote=bool(flags & wire.RTR), dlc=dlc).duration_s(BITRATE)


# the contention of tests/test_bus_embedded.py's arbitration test, as times
CONTEST = [(_rec(0x7FF, bytes(8)), 10.0),  # alone on an idle bus: starts at once
           (_rec(0x100), 10.01), (_rec(0x100, flags=wire.RTR), 10.02),
           (_rec(0x0400_0000, b"\0", wire.EXT), 10.03),
           (_rec(0x0FF), 10.04), (_rec(0x0000_0001, b"\0", wire.EXT), 10.05),
           (_rec(0x101, flags=wire.RTR), 10.06)]
WON = [0x7FF, 0x0000_0001, 0x0FF, 0x100, 0x100, 0x0400_0000, 0x101]


def _run(tl: Timeline, frames, horizons) -> list:
    """Submit ``frames`` (rec, t) one by one, advancing to each horizon after each."""
    out = []
    for (rec, t), h in zip(frames, horizons):
        tl.submit(rec, t, rec)
        out += tl.advance(h)
    return out + tl.advance(1e9)


def _check_arbitration(out: list) -> None:
    assert [rec[2] for _tag, rec, _s, _e in out] == WON
    assert out[3][1][0] == 0 and out[4][1][0] == wire.RTR  # data beats remote at ID 0x100


def test_contenders_go_in_arbitration_order_back_to_back():
    out = _run(Timeline(BITRATE), CONTEST, [t for _rec, t in CONTEST])
    _check_arbitration(out)
    assert out[0][2] == 10.0  # idle bus, nothing pending: it starts when sent
    for (_t, rec, sof, eof), prev in zip(out, [None] + out):
        assert eof - sof == pytest.approx(_dur(rec), abs=1e-12)
        if prev is not None:  # all waited on the blocker: each starts as the last one ends
            assert sof == prev[3]


def test_an_idle_bus_starts_each_frame_when_sent():
    tl = Timeline(1_000_000)
    out = _run(tl, [(_rec(0x500 - k, bytes(8)), 1.0 + k * 0.01) for k in range(5)],
               [1.0 + k * 0.01 for k in range(5)])
    assert [sof for _t, _r, sof, _e in out] == [1.0 + k * 0.01 for k in range(5)]
    assert tl.pending == 0 and tl.next_decision() is None


def test_a_frame_sent_after_the_decision_waits_its_turn():
    tl = Timeline(BITRATE)
    tl.submit(_rec(0x300), 1.0)
    assert [r[2] for _t, r, _s, _e in tl.advance(1.0)] == [0x300]
    tl.submit(_rec(0x200), 1.001)  # while 0x300 holds the bus
    tl.submit(_rec(0x100), tl.bus_free + 0.001)  # after the bus fell idle: too late to contend
    assert tl.advance(tl.bus_free - 1e-6) == []  # the bus is busy: nothing decided
    assert tl.next_decision() == tl.bus_free
    out = tl.advance(1e9)
    assert [r[2] for _t, r, _s, _e in out] == [0x200, 0x100]


def test_identical_input_gives_identical_times_whatever_the_horizons():
    frames = [(_rec(0x100 + (k * 37) % 50, bytes(k % 9)), 5.0 + k * 0.02) for k in range(200)]
    eager = _run(Timeline(BITRATE), frames, [t for _r, t in frames])  # decides at each record
    lazy = _run(Timeline(BITRATE), frames, [0.0] * len(frames))  # decides at the end only
    assert eager == lazy  # the same floats, bit for bit
    assert [e for *_x, e in eager] == sorted(e for *_x, e in eager)


def test_an_inverted_arbitration_rule_fails_the_expectation():
    inverted = Timeline(BITRATE, key=lambda aid, flags: -wire.arbitration_key(aid, flags))
    out = _run(inverted, CONTEST, [t for _rec, t in CONTEST])
    with pytest.raises(AssertionError):
        _check_arbitration(out)


def test_a_view_skips_garbage_and_holds_forged_times():
    fifo = bytearray()

    def rec(aid: int, t: float, flags: int = 0) -> bytes:
        return wire.HEADER.pack(wire.FRAME, flags, 0, 0, aid, t, t)

    now = time.monotonic()
    view = View(Timeline(BITRATE), lambda: (time.monotonic(), bytes(fifo)))
    bad = view.feed(rec(0x10, now - 0.5) + b"\xff" * 40 + rec(0x20, now - 0.4)
                    + rec(0x30, now + 50.0)  # forged: in the future
                    + rec(0x40, now - 0.3, wire.OWN))
    assert bad == 1 and view.bad == 1
    assert view.horizon == now - 0.3  # the forged time moved nothing
    out = list(view.decided) + view.timeline.advance(1e12)
    assert [r[2] for _t, r, _s, _e in out] == [0x10, 0x20, 0x30, 0x40]
    assert out[3][0] == wire.OWN  # the mark stays a tag, out of the record


# -- between processes -----------------------------------------------------
def _serve(channel: str, *extra: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "rig.bus.embedded.server", "--channel",
                             channel, *extra],
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    wait_bus(channel, proc)  # it answers: a node cannot race it and start its own
    return proc


@pytest.mark.skipif(not direct.available(), reason="no named pipes here")
@pytest.mark.parametrize("relay", [False, True])
def test_bitrate_frames_go_node_to_node(per_frame_path, nodes, relay):
    channel = "relayed" if relay else "direct"  # each its own server
    server = _serve(channel, "--relay") if relay else None  # no --auto: a loaded machine
    try:  # may start the nodes slowly
        a, b = (nodes(channel=channel, receive_own_messages=True) for _ in range(2))
        nodes.ready(a, b)
        a.do("send", [std(0x100 + k % 5, bytes([k]) + bytes(7)) for k in range(40)], wait=False)
        b.do("send", [std(0x110 + k % 5, bytes([k]) + bytes(7)) for k in range(40)], wait=False)
        a.wait("done")
        b.wait("done")
        a.do("recv", [80, 20])
        b.do("recv", [80, 20])
        assert [(r[0], r[5]) for r in a.rx] == [(r[0], r[5]) for r in b.rx]  # one order
        bit_times = [frame_bits(r[0], bytes.fromhex(r[5])).duration_s(1_000_000) for r in a.rx]
        assert all(r[7] - r[8] == pytest.approx(d, abs=2.0 ** -22) for r, d in zip(a.rx, bit_times))
        st = stats(channel)
        assert st["delivery"] == ("server" if relay else "direct")
        assert (st["frames"], st["timing"]) == (80, "bitrate")
        assert st["busy_s"] == pytest.approx(sum(bit_times), rel=1e-9)
        if relay:  # 80 in, 80 x 2 out (each node receives its own as well)
            assert st["socket_frames"] == 240
        else:  # no frame crossed the server's socket
            assert st["socket_frames"] == 0
    finally:
        if server is not None:
            server.terminate()
            try:
                assert server.wait(15) == 0
            except subprocess.TimeoutExpired:  # seen once: its stack, to the test's output
                server.send_signal(signal.SIGUSR1)
                time.sleep(1.0)
                server.kill()
                raise


def test_a_full_tx_fifo_makes_send_time_out(nodes):
    bus = EmbeddedBus("t", bitrate=BITRATE, linger=0.3)  # 8 bytes: >= 0.11 s on the wire each
    try:
        msg = can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(8))
        with pytest.raises(can.CanOperationError, match="saturated"):
            # 2 x the queue: the sends would have to take 28 s for the queue to drain meanwhile
            for k in range(2 * TX_QUEUE_LIMIT):
                bus.send(msg, timeout=0.01)
        assert k >= TX_QUEUE_LIMIT  # never before the queue is full
    finally:
        bus.shutdown()
