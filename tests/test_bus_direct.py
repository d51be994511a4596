"""Direct delivery in ideal timing: node to node under one lock, the server counting aside."""

from __future__ import annotations

import contextlib
import inspect
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import can
import pytest

from rig.bus.embedded import direct, wire
from rig.bus.embedded.client import EmbeddedBus, stats

from conftest import ROOT, std, timeout_scale

# every test here runs on both per-frame paths: the C module and the Python fallback
pytestmark = [pytest.mark.skipif(not direct.available(), reason="no named pipes here"),
              pytest.mark.usefixtures("per_frame_path")]


def _serve(*extra: str, channel: str = "t") -> subprocess.Popen:
    """A server of ``channel`` in the foreground, once it listens."""
    proc = subprocess.Popen([sys.executable, "-m", "rig.bus.embedded.server", "--channel", channel,
                             "--timing", "ideal", "--auto", "--linger", "0.3", *extra],
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    deadline = time.monotonic() + 15
    while not wire.socket_path(channel).exists():
        assert proc.poll() is None and time.monotonic() < deadline, "server did not start"
        time.sleep(0.02)
    return proc


@pytest.mark.parametrize("relay", [False, True])
def test_three_nodes_one_order_direct_and_relayed(nodes, relay):
    # a channel of its own: the other case's auto-started server may still linger on "t"
    channel = "relayed" if relay else "t"
    server = _serve("--relay", channel=channel) if relay else None
    ns = [nodes(channel=channel, timing="ideal", receive_own_messages=True) for _ in range(3)]
    nodes.ready(*ns)
    for i, n in enumerate(ns):
        n.do("send", [std(0x200 + i, bytes([i, k % 256]) + bytes(6)) for k in range(300)],
             wait=False)
    for n in ns:
        n.wait("done")
        n.do("recv", [900, 10])
    orders = [[(r[0], r[5]) for r in n.rx] for n in ns]
    assert len(orders[0]) == 900 and orders[0] == orders[1] == orders[2]
    stamps = [r[7] for r in ns[0].rx]
    assert stamps == sorted(stamps)  # stamped under the lock: they rise along the order
    st = stats(channel)
    assert st["delivery"] == ("server" if relay else "direct")
    assert st["frames"] == 900
    assert st["per_id"] == {"0x200": 300, "0x201": 300, "0x202": 300}
    if server is not None:
        for n in ns:
            n.close()
        assert server.wait(15) == 0


def test_a_socket_node_and_direct_nodes_share_the_order(nodes):
    """A node speaking only the socket protocol (no FIFO) is relayed by the server."""
    a = nodes(channel="t", timing="ideal")
    nodes.ready(a)
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    raw.connect(str(wire.socket_path("t")))
    raw.sendall(wire.HEADER.pack(wire.HELLO, 0, 0, 0, 0, 0.0, float(wire.VERSION)))
    raw.settimeout(10)
    buf = b""
    while len(buf) < wire.HEADER.size:
        buf += raw.recv(4096)
    welcome = wire.HEADER.unpack_from(buf)
    assert welcome[0] == wire.WELCOME and welcome[3] == wire.EPOCH.size  # payload: the epoch offset
    while len(buf) < wire.HEADER.size + welcome[3]:
        buf += raw.recv(4096)
    buf = buf[wire.HEADER.size + welcome[3]:]
    raw.sendall(wire.HEADER.pack(wire.FRAME, 0, 2, 2, 0x33, time.monotonic(), 0.0) + b"\x01\x02")
    a.do("recv", [1, 10])
    assert [(r[0], r[5]) for r in a.rx] == [(0x33, "0102")]
    a.do("send", [std(0x44, b"\x09")])
    while len(buf) < wire.HEADER.size + 1:
        buf += raw.recv(4096)
    kind, _flags, dlc, length, aid, sof, eof = wire.HEADER.unpack_from(buf)
    assert (kind, aid, dlc, buf[wire.HEADER.size:wire.HEADER.size + length]) == \
        (wire.FRAME, 0x44, 1, b"\x09")
    assert sof == eof
    raw.close()
    assert stats("t")["frames"] == 2


def test_a_killed_node_leaves_the_bus_working(nodes):
    a, b, victim = (nodes(channel="t", timing="ideal") for _ in range(3))
    nodes.ready(a, b, victim)
    def members() -> int:
        return len(list(direct.fifo_dir("t").iterdir()))

    assert members() == 4  # three nodes and the server
    os.kill(victim.proc.pid, signal.SIGKILL)
    victim.proc.wait(10)
    a.do("send", [std(0x10 + k) for k in range(20)])
    b.do("recv", [20, 10])
    assert [r[0] for r in b.rx] == [0x10 + k for k in range(20)]
    deadline = time.monotonic() + 5
    while members() != 3 and time.monotonic() < deadline:
        time.sleep(0.05)  # the server frees the slot when the victim's connection closes
    assert members() == 3
    st = stats("t")
    assert st["nodes"] == 2 and st["frames"] == 20 and st["errors"]["rx_overruns"] == 0


def test_a_node_that_does_not_read_loses_frames_alone(nodes):
    """Its full FIFO is its overrun at once: no send waits for it (tests/test_security_bus.py
    names the node by pid)."""
    tx = EmbeddedBus("t", timing="ideal", linger=0.3)
    reader = EmbeddedBus("t", timing="ideal", linger=0.3)
    sleeper = EmbeddedBus("t", timing="ideal", linger=0.3)  # never reads
    n = direct.PIPE_SIZE // (wire.HEADER.size + 8) + 2000  # more than its FIFO holds
    got: list[int] = []

    progress = threading.Condition()

    def read() -> None:
        while len(got) < n:
            m = reader.recv(5)
            if m is None:
                return
            with progress:
                got.append(int.from_bytes(m.data[:4], "little"))
                progress.notify()

    t = threading.Thread(target=read)
    t.start()
    try:
        for k in range(n):
            if k % 1000 == 0:  # the reader keeps within 1000 frames: it never overruns
                with progress:
                    assert progress.wait_for(lambda: len(got) >= k - 1000, 30)
            tx.send(can.Message(arbitration_id=0x99, is_extended_id=False,
                                data=k.to_bytes(4, "little") + bytes(4)))
        t.join(30)
        assert got == list(range(n))  # the reader lost nothing
        lost = stats("t")["errors"]["rx_overruns"]
        assert 0 < lost <= n  # the sleeper's FIFO filled; it alone lost frames
    finally:
        for bus in (tx, reader, sleeper):
            bus.shutdown()


def test_the_server_going_away_is_an_error(nodes):
    server = _serve()
    node = EmbeddedBus("t", timing="ideal", start_server=False)
    try:
        server.send_signal(signal.SIGTERM)
        server.wait(10)
        with pytest.raises(wire.ServerGoneError, match=r"bus server of channel t \(pid \d+\) is gone"):
            node.recv(5)
    finally:
        node.shutdown()


def test_an_own_frame_wakes_a_receiver_blocked_in_another_thread(nodes):
    bus = EmbeddedBus("t", timing="ideal", receive_own_messages=True, linger=0.3)
    got: list = []
    t = threading.Thread(target=lambda: got.append(bus.recv(10)))
    try:
        t.start()
        time.sleep(0.2)  # let it block in select
        bus.send(can.Message(arbitration_id=0x66, is_extended_id=False, data=b"\x05"))
        t.join(15)
        assert got and got[0] is not None and got[0].arbitration_id == 0x66
        assert not got[0].is_rx
    finally:
        bus.shutdown()


# -- the receive path's record parsing, without a bus -------------------------------
def _record(aid: int, flags: int, data: bytes, t: float) -> bytes:
    return wire.HEADER.pack(wire.FRAME, flags, len(data), len(data), aid, t, t + 1e-4) + data


@pytest.mark.parametrize("cut", [None, 3, 25, 30, 40, 70])
def test_records_parse_whole_or_cut_anywhere(per_frame_path, cut):
    """One record, several, or a read that ends inside a record: the same messages."""
    from collections import deque
    from types import SimpleNamespace

    from rig.bus.embedded import messages

    stream = (_record(0x123, 0, b"\x01\x02", 1.0)
              + _record(0x1ABCDE, wire.EXT | wire.OWN, bytes(range(8)), 2.0)
              + wire.HEADER.pack(wire.STATS, 0, 0, 3, 0, 0.0, 0.0) + b"{}\n"  # not a frame
              + _record(0x7FF, wire.FD | wire.BRS | wire.ESI, bytes(12), 3.0))
    node = SimpleNamespace(channel="t", _rx=deque(), _offset=0.0, _min_time=0.0,
                           _skipping=False, _bad=0,
                           _frames=messages.c_parser() if per_frame_path == "c" else None)
    buf = bytearray()
    pieces = [stream] if cut is None else [stream[:cut], stream[cut:]]
    for piece in pieces:
        EmbeddedBus._parse(node, buf, piece)
    got = list(node._rx)
    assert not buf
    assert [(m.arbitration_id, m.is_extended_id, m.is_fd, m.bitrate_switch,
             m.error_state_indicator, m.is_rx, bytes(m.data), m.dlc, m.channel) for m in got] == [
        (0x123, False, False, False, False, True, b"\x01\x02", 2, "t"),
        (0x1ABCDE, True, False, False, False, False, bytes(range(8)), 8, "t"),
        (0x7FF, False, True, True, True, True, bytes(12), 12, "t")]
    assert [(m.sof_timestamp, m.timestamp) for m in got] == [
        (1.0, 1.0001), (2.0, 2.0001), (3.0, 3.0001)]


def test_message_factory_matches_keyword_construction(monkeypatch):
    """Positional construction (python-can 4's order) builds what the keywords build."""
    from rig.bus.embedded import messages

    assert messages.new_message is messages.EmbeddedMessage  # this python-can's order matches
    args = (1.5, 0x42, True, False, False, "t", 3, b"abc", False, True, False, False)
    fast = messages.new_message(*args)
    monkeypatch.setattr(messages.inspect, "signature", lambda f: inspect.Signature())  # no order
    slow = messages.message_factory()(*args)  # the fallback: keywords by name
    assert slow.equals(fast, timestamp_delta=None) and slow.timestamp == 1.5
    assert slow.channel == "t" and bytes(slow.data) == b"abc" and slow.dlc == 3


@pytest.mark.parametrize("log_level", [None, 9])
def test_recv_filters_and_logs_as_python_can_does(nodes, caplog, log_level):
    """``recv`` skips BusABC's wrapper only when it has neither filters nor a log to feed."""
    tx = EmbeddedBus("t", timing="ideal", linger=0.3)
    rx = EmbeddedBus("t", timing="ideal", linger=0.3,
                     can_filters=[{"can_id": 0x100, "can_mask": 0x7F0}])
    if log_level is not None:
        caplog.set_level(log_level, logger="can.bus")
    try:
        for ident in (0x200, 0x105, 0x106):
            tx.send(can.Message(arbitration_id=ident, is_extended_id=False, data=b"\x01"))
        got = [rx.recv(2) for _ in range(2)]
        assert [m.arbitration_id for m in got] == [0x105, 0x106]  # 0x200 filtered out
        assert rx.recv(0.05) is None
        rx.set_filters(None)
        tx.send(can.Message(arbitration_id=0x200, is_extended_id=False, data=b"\x02"))
        last = rx.recv(2)
        assert last is not None and last.arbitration_id == 0x200 and bytes(last.data) == b"\x02"
        assert rx.recv(0.05) is None  # a timeout still gives None
        logged = [r for r in caplog.records if r.name == "can.bus" and "Received" in r.msg]
        assert len(logged) == (3 if log_level else 0)
    finally:
        rx.shutdown()
        tx.shutdown()


def test_nodes_are_written_before_the_counting_server(nodes):
    """A waiting receiver's FIFO comes before the server's, also for a node that joins late."""
    buses = [EmbeddedBus("t", timing="ideal", linger=0.3) for _ in range(2)]
    msg = can.Message(arbitration_id=0x5, is_extended_id=False, data=b"\x01")
    try:
        port = buses[0]._direct

        def states() -> list[int]:
            slots = [direct.SLOT.unpack_from(port._map, direct.HEAD.size + i * direct.SLOT.size)
                     for i in range(direct.MAX_NODES)]
            by_token = {tok: state for state, _pid, tok in slots if state}
            return [by_token[tok] for tok in port._peers]

        buses[0].send(msg)
        assert states() == [direct._USED, direct._COUNTER]
        buses.append(EmbeddedBus("t", timing="ideal", linger=0.3))
        buses[0].send(msg)
        assert states() == [direct._USED, direct._USED, direct._COUNTER]
        assert [b.recv(1).data for b in buses[1:]] == [bytearray(b"\x01")] * 2
    finally:
        for bus in buses:
            bus.shutdown()


def test_a_node_that_cannot_open_a_new_members_fifo_fails_alone(nodes):
    """Its own failure (here no file descriptor left, as EMFILE): its send is the error, and the
    member it could not reach keeps its slot and the other nodes' frames. Before, every failure to
    open a FIFO counted as that member being dead: one node out of descriptors freed everyone."""
    import resource

    first = EmbeddedBus("t", timing="ideal", linger=0.3)
    joined_r, joined_w = os.pipe()
    go_r, go_w = os.pipe()
    out_r, out_w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: no pytest, no exceptions out of here
        code = 1
        try:
            bus = EmbeddedBus("t", timing="ideal", linger=0.3)
            bus.send(can.Message(arbitration_id=0x01, data=b"\x01", is_extended_id=False))
            os.write(joined_w, b"j")
            os.read(go_r, 1)  # a new member has joined: its FIFO is opened at the next send
            soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
            resource.setrlimit(resource.RLIMIT_NOFILE, (max(map(int, os.listdir("/proc/self/fd"))) + 1, hard))
            filler = []
            with contextlib.suppress(OSError):  # every descriptor below the limit taken
                while True:
                    filler.append(os.open(os.devnull, os.O_RDONLY))
            try:
                bus.send(can.Message(arbitration_id=0x02, data=b"\x02", is_extended_id=False))
                said = "sent"
            except can.CanOperationError as exc:
                said = f"{type(exc).__name__}: {exc}"
            finally:
                for fd in filler:
                    os.close(fd)
                resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
            bus.send(can.Message(arbitration_id=0x03, data=b"\x03", is_extended_id=False))
            os.write(out_w, said.encode() + b"\n")
            bus.shutdown()
            code = 0
        except BaseException as exc:  # reported to the test through the pipe
            os.write(out_w, f"error {exc!r}\n".encode())
        os._exit(code)
    late = None
    try:
        assert os.read(joined_r, 1) == b"j"
        late = EmbeddedBus("t", timing="ideal", linger=0.3)
        os.write(go_w, b"g")
        with os.fdopen(out_r) as lines:
            said = lines.readline().strip()
        os.waitpid(pid, 0)
        first.send(can.Message(arbitration_id=0x10, data=b"\x10", is_extended_id=False))
        to_late = [late.recv(10 * timeout_scale()) for _ in range(2)]
        to_first = [first.recv(10 * timeout_scale()) for _ in range(2)]
    finally:
        for bus in (first, late):
            if bus is not None:
                bus.shutdown()
        for fd in (joined_r, joined_w, go_r, go_w, out_w):
            os.close(fd)
    assert said.startswith("BusDeadError") and "Too many open files" in said, said
    assert [m.arbitration_id for m in to_late if m is not None] == [0x03, 0x10]
    assert [m.arbitration_id for m in to_first if m is not None] == [0x01, 0x03]
