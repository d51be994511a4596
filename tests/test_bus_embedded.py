"""The embedded bus between real separate processes: order, arbitration, timing, load, errors."""

from __future__ import annotations

import socket
import time

import can
import pytest

from rig.bus.bitlen import message_bits
from rig.bus.embedded import wire
from rig.bus.embedded.client import EmbeddedBus, stats
from rig.errors import BusError, ConfigError, FrameError

from conftest import std

# Message times are floats of epoch seconds: each is the bus's exact time rounded to 2**-22 s
# (1.7e9 s needs 31 bits of the 53), so a difference of two is within one such step.
EPOCH_ULP = 2.0 ** -22


@pytest.mark.parametrize("timing", ["ideal", "bitrate"])
def test_three_nodes_see_one_global_order(per_frame_path, nodes, timing):
    ns = [nodes(channel="t", timing=timing, receive_own_messages=True) for _ in range(3)]
    nodes.ready(*ns)
    for i, n in enumerate(ns):  # all three send at once, interleaving
        frames = [std(0x100 + 0x10 * i + k % 7, bytes([i, k % 256]) + b"\x00" * 6)
                  for k in range(150)]
        n.do("send", frames, wait=False)
    for n in ns:
        n.wait("done")
        n.do("recv", [450, 10])
    orders = [[(r[0], r[5]) for r in n.rx] for n in ns]
    assert len(orders[0]) == 450
    assert orders[0] == orders[1] == orders[2]
    stamps = [r[7] for r in ns[0].rx]
    assert stamps == sorted(stamps)
    for i, n in enumerate(ns):  # own frames are marked as sent, others as received
        assert all(r[9] == (r[0] & 0xF0 != 0x10 * i) for r in n.rx if r[0] >> 8 == 1)


def test_contending_frames_go_out_in_arbitration_order(per_frame_path, nodes):
    # 1000 bit/s: the blocker holds the bus ~0.13 s, long enough for the others to queue
    blocker, a, c, rx = (nodes(channel="t", bitrate=1000) for _ in range(4))
    nodes.ready(blocker, a, c, rx)
    blocker.do("send", [std(0x7FF)])
    a.do("send", [std(0x100), [0x100, False, True, False, False, ""],
                  [0x0400_0000, True, False, False, False, "00"]], wait=False)
    c.do("send", [std(0x0FF), [0x0000_0001, True, False, False, False, "00"],
                  [0x101, False, True, False, False, ""]], wait=False)
    a.wait("done")
    c.wait("done")
    rx.do("recv", [7, 15])
    got = [(r[0], r[1], r[2]) for r in rx.rx]
    assert got == [
        (0x7FF, False, False),        # on the wire before the others arrived
        (0x0000_0001, True, False),   # base ID 0x000
        (0x0FF, False, False),
        (0x100, False, False),        # standard data
        (0x100, False, True),         # standard remote: RTR recessive, loses to data
        (0x0400_0000, True, False),   # base 0x100 extended: SRR/IDE recessive, loses
        (0x101, False, True),
    ]


@pytest.mark.parametrize("fd", [False, True])
def test_back_to_back_frames_are_spaced_by_their_bit_time(nodes, fd):
    # at 125 kbit/s a frame holds the bus for about 1 ms, far longer than a send takes: the
    # frames queue even when the sender is descheduled for a few ms (at 1 Mbit/s 0.1 ms sufficed
    # to let the queue drain, and a loaded machine failed the count below)
    bitrate, data_bitrate = 125_000, 1_000_000
    opts = dict(fd=True, data_bitrate=data_bitrate) if fd else {}
    tx, rx = (nodes(channel="t", bitrate=bitrate, **opts) for _ in range(2))
    nodes.ready(tx, rx)
    sizes = [0, 1, 8, 12, 64] if fd else [0, 1, 3, 8]
    frames = [[0x200 + k // 4, k % 3 == 0, False, fd, fd and k % 2 == 1,
               bytes((k * 37 + j) % 256 for j in range(sizes[k % len(sizes)])).hex()]
              for k in range(60)]
    tx.do("send", frames)
    rx.do("recv", [60, 10])
    assert len(rx.rx) == 60
    for prev, cur in zip(rx.rx, rx.rx[1:]):
        msg = can.Message(arbitration_id=cur[0], is_extended_id=cur[1], is_fd=cur[3],
                          bitrate_switch=cur[4], data=bytes.fromhex(cur[5]))
        bit_time = message_bits(msg).duration_s(bitrate, data_bitrate if fd else None)
        assert cur[7] - cur[8] == pytest.approx(bit_time, abs=EPOCH_ULP)  # eof - sof
        if cur[8] <= prev[7] + EPOCH_ULP:  # queued behind prev: starts the moment it ends
            assert cur[7] - prev[7] == pytest.approx(bit_time, abs=EPOCH_ULP)
    back_to_back = sum(cur[8] == pytest.approx(prev[7], abs=EPOCH_ULP)
                       for prev, cur in zip(rx.rx, rx.rx[1:]))
    # the sender outruns the bus, so frames queue and the rule above is exercised (nearly all 59
    # pairs); a sender descheduled by a neighbour for many frame times lets the queue drain
    assert back_to_back >= 20


@pytest.mark.parametrize("timing", ["bitrate", "ideal"])  # ideal: counted by the server aside
def test_bus_load_at_a_known_offered_load(per_frame_path, nodes, timing):
    tx, rx = nodes(channel="t", timing=timing), nodes(channel="t", timing=timing)
    nodes.ready(tx, rx)
    frame = std(0x181, bytes(range(8)))
    bits = message_bits(can.Message(arbitration_id=0x181, is_extended_id=False,
                                    data=bytes(range(8)))).total
    tx.do("periodic", [frame, 0.002, 600])  # 500 frames/s for 1.2 s
    st = stats("t")
    offered = 500 * bits / 1_000_000  # analytic: rate x frame bit time / bitrate
    assert st["frames"] == 600 and st["per_id"] == {"0x181": 600}
    assert st["busy_s"] == pytest.approx(600 * bits / 1e6, rel=1e-9)
    # the window ends at the stats call: one that comes late (a loaded machine, a server in idle
    # time) holds fewer of the frames; a sender that catches up after a stall puts more of them
    # into the window, but never more than all 600 (1.2x the offered load over 1 s); busy_s
    # above is the exact figure
    assert 0.5 * offered <= st["load_window"] <= st["busy_s"] / st["window_s"] * (1 + 1e-9)
    assert st["busy_s"] / st["window_s"] == pytest.approx(1.2 * offered, rel=1e-9)  # the 1 s window
    assert st["errors"] == {"invalid_frames": 0, "protocol_errors": 0, "rx_overruns": 0}


def test_filters_and_own_messages(per_frame_path, nodes, monkeypatch):
    tx = nodes(channel="t")
    nodes.ready(tx)
    filtered = EmbeddedBus("t", can_filters=[{"can_id": 0x120, "can_mask": 0x7F0,
                                              "extended": False}], receive_own_messages=True)
    try:
        tx.do("send", [std(0x121), std(0x130), [0x121, True, False, False, False, "00"],
                       std(0x12F)])
        filtered.send(can.Message(arbitration_id=0x125, is_extended_id=False, data=b"\x01"))
        got = [filtered.recv(5) for _ in range(3)]
        assert sorted((m.arbitration_id, m.is_rx) for m in got) == \
            [(0x121, True), (0x125, False), (0x12F, True)]  # order: arbitration decides
        assert filtered.recv(0.2) is None
    finally:
        filtered.shutdown()


INVALID = [
    (dict(arbitration_id=0x100, is_extended_id=False, dlc=9, data=bytes(9)), "exceeds 8"),
    (dict(arbitration_id=0x800, is_extended_id=False, data=b""), "is_extended_id"),
    (dict(arbitration_id=0x2000_0000, is_extended_id=True, data=b""), "0x1FFFFFFF"),
    (dict(arbitration_id=0x100, is_extended_id=False, is_fd=True, data=bytes(12)), "classic"),
    (dict(arbitration_id=0x100, is_extended_id=False, bitrate_switch=True, data=b""), "FD"),
    (dict(arbitration_id=0x100, is_extended_id=False, dlc=4, data=bytes(3)), "DLC 4"),
    (dict(arbitration_id=0x100, is_extended_id=False, is_error_frame=True), "error frame"),
]


@pytest.mark.parametrize("fields,words", INVALID)
def test_invalid_frames_raise_in_the_sender(per_frame_path, nodes, fields, words):
    node = EmbeddedBus("t", timing="ideal", linger=0.3)
    try:
        with pytest.raises(FrameError, match=words) as err:
            node.send(can.Message(check=False, **fields))
        assert isinstance(err.value, ValueError)
        assert err.value.frame_id == fields["arbitration_id"]
    finally:
        node.shutdown()


@pytest.mark.parametrize("fields,words", [
    (dict(is_fd=True, data=bytes(9)), "not one of"),
    (dict(is_fd=True, is_remote_frame=True, data=b""), "no remote"),
])
def test_invalid_fd_frames(nodes, fields, words):
    node = EmbeddedBus("t", fd=True, linger=0.3)
    try:
        with pytest.raises(FrameError, match=words):
            node.send(can.Message(arbitration_id=0x10, is_extended_id=False, check=False,
                                  **fields))
    finally:
        node.shutdown()


@pytest.mark.parametrize("kwargs,error,words", [
    (dict(bitrate=10), ConfigError, "bitrate 10"),
    (dict(bitrate="fast"), ConfigError, "bit/s"),
    (dict(timing="sloppy"), ConfigError, "ideal, bitrate|bitrate, ideal"),
    (dict(data_bitrate=2_000_000, fd=False), ConfigError, "CAN FD"),
    (dict(bitrat=500_000), ConfigError, "bitrat"),
    (dict(channel="../x"), ConfigError, "plain name"),
    (dict(start_server=False, channel="nobody"), BusError, "rig bus serve"),
])
def test_bad_settings(nodes, kwargs, error, words):
    with pytest.raises(error, match=words):
        EmbeddedBus(**{"channel": "t", **kwargs})


def test_a_second_node_with_other_settings_is_refused(nodes):
    first = nodes(channel="t", bitrate=500_000)
    nodes.ready(first)
    with pytest.raises(BusError, match="500000"):
        EmbeddedBus("t", bitrate=250_000)
    joined = EmbeddedBus("t")  # no bitrate given: joins the running bus
    try:
        assert joined.bitrate == 500_000 and joined.timing == "bitrate"
    finally:
        joined.shutdown()


def test_server_survives_garbage(nodes):
    a, b = nodes(channel="t", timing="ideal"), nodes(channel="t", timing="ideal")
    nodes.ready(a, b)
    path = str(wire.socket_path("t"))
    for junk in (b"\xff" * 500, b"\x01" * 25,  # a frame before hello
                 wire.HEADER.pack(wire.HELLO, 0, 0, 0, 0, 0.0, 1.0)
                 + wire.HEADER.pack(wire.FRAME, 0, 15, 15, 0x10, 0.0, 0.0) + bytes(15),
                 wire.HEADER.pack(wire.HELLO, 0, 0, 0, 0, 0.0, 1.0)
                 + wire.HEADER.pack(wire.FRAME, 0, 0, 65535, 0, 0.0, 0.0)):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(path)
        s.sendall(junk)
        s.close()
    a.do("send", [std(0x55)])
    b.do("recv", [1, 10])
    assert [r[0] for r in b.rx] == [0x55]
    st = stats("t")
    assert st["errors"]["invalid_frames"] == 1  # DLC 15 on classic CAN
    assert st["errors"]["protocol_errors"] == 3  # unknown kind, no hello, 64 K frame
    assert st["nodes"] == 2


def test_racing_starters_share_one_server(nodes):
    ns = [nodes(channel="t", receive_own_messages=True, timing="ideal") for _ in range(4)]
    nodes.ready(*ns)
    for i, n in enumerate(ns):
        n.do("send", [std(0x10 + i)])
    for n in ns:
        n.do("recv", [4, 10])
        assert sorted(r[0] for r in n.rx) == [0x10, 0x11, 0x12, 0x13]  # one bus, not four
    assert stats("t")["nodes"] == 4


def test_ideal_timing_delivers_at_once(per_frame_path, nodes):
    a, b = nodes(channel="t", timing="ideal"), nodes(channel="t", timing="ideal")
    nodes.ready(a, b)
    sent = time.time()
    a.do("send", [std(0x1, b"") for _ in range(5)])
    b.do("recv", [5, 10])
    assert all(r[7] == r[8] for r in b.rx)  # sof == eof: no bit time
    assert all(sent - 1 < r[7] < time.time() for r in b.rx)  # epoch seconds, as python-can's


@pytest.mark.parametrize("timing", ["ideal", "bitrate"])
def test_a_runtime_directory_longer_than_a_unix_socket_address(tmp_path, monkeypatch, timing):
    """sun_path holds 108 bytes: a deeper runtime directory (a user's, or pytest's own with a long
    name) is reached through a descriptor of the directory, and the bus works as anywhere."""
    deep = tmp_path / ("d" * 60) / ("e" * 60)
    deep.mkdir(parents=True, mode=0o700)
    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(deep))
    channel = "a-long-channel-name-0123456789"
    assert len(str(wire.socket_path(channel))) > 108
    a = EmbeddedBus(channel, timing=timing, linger=0.3)
    b = EmbeddedBus(channel, timing=timing, linger=0.3)
    try:
        a.send(can.Message(arbitration_id=0x42, data=b"\x01\x02", is_extended_id=False))
        got = b.recv(10)
        st = stats(channel)
    finally:
        a.shutdown()
        b.shutdown()
    assert got is not None and got.arbitration_id == 0x42 and bytes(got.data) == b"\x01\x02"
    assert st["nodes"] == 2 and wire.socket_path(channel).is_socket()
