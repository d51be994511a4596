"""The recorder's kernel receive queue: deepened, read, and its drops reported.

The host has no AF_CAN, so a loopback UDP socket stands in for the SocketCAN one: the kernel
keeps the same per-socket counters (``SO_MEMINFO``: queued bytes, buffer, drops) for both.
The SocketCAN socket itself: tests/vcan/test_vcan_recorder.py, in the guest.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import threading
from dataclasses import dataclass

import can
import pytest

from rig.recording import iter_recorded, kernelq
from rig.recording.node import KERNEL_QUEUE_BYTES, record

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SO_MEMINFO is Linux's")


@dataclass
class SocketOnly:
    """A bus-shaped object with only the ``socket`` attribute the recorder asks for."""

    socket: socket.socket


def _udp_pair() -> tuple[socket.socket, socket.socket]:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.connect(rx.getsockname())
    return rx, tx


def _overflow(rx: socket.socket, tx: socket.socket) -> None:
    """Send datagrams nobody reads until the kernel drops more of them."""
    before = kernelq.read(SocketOnly(rx)).drops
    for _ in range(1000):  # a 2 KiB buffer holds a few datagrams: the first round drops
        tx.send(b"x" * 16)
        if kernelq.read(SocketOnly(rx)).drops > before:
            return
    raise AssertionError("the kernel never dropped a datagram")


def test_no_socket_no_figures():
    bus = can.Bus(interface="virtual", channel=f"kq-{os.getpid()}")
    try:
        assert kernelq.deepen(bus, 1 << 20) is None
        assert kernelq.read(bus) is None
    finally:
        bus.shutdown()


def test_deepen_reaches_the_request_as_root_and_read_sees_it():
    rx, tx = _udp_pair()
    with rx, tx:
        granted = kernelq.deepen(SocketOnly(rx), KERNEL_QUEUE_BYTES)
        info = kernelq.read(SocketOnly(rx))
        assert info is not None and info.rcvbuf_bytes == granted
        if os.geteuid() == 0:  # SO_RCVBUFFORCE passes net.core.rmem_max (often 208 KiB)
            assert granted >= KERNEL_QUEUE_BYTES
        tx.send(b"frame")
        assert kernelq.read(SocketOnly(rx)).queued_bytes > 0  # the kernel counts skb memory


def test_read_counts_the_kernels_drops():
    rx, tx = _udp_pair()
    with rx, tx:
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)  # the kernel's minimum
        _overflow(rx, tx)
        assert kernelq.read(SocketOnly(rx)).drops > 0


class UdpBus(can.BusABC):
    """A bus that receives nothing but whose ``socket`` the test overflows mid-recording."""

    def __init__(self, sock: socket.socket) -> None:
        super().__init__(channel="udp")
        self.socket = sock
        self.received = threading.Event()
        self._nothing = threading.Event()  # never set

    def _recv_internal(self, timeout: float | None):
        self.received.set()
        self._nothing.wait(timeout or 0.0)  # nothing ever arrives: sleep the timeout
        return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("receive-only")


def test_record_reports_the_drops_of_its_own_time_only(tmp_path, monkeypatch):
    monkeypatch.setattr(kernelq, "deepen", lambda bus, nbytes: None)  # the tiny buffer stays
    rx, tx = _udp_pair()
    with rx, tx:
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
        _overflow(rx, tx)  # before the recording: not its loss
        bus = UdpBus(rx)
        stop = threading.Event()

        def overflow_then_stop() -> None:
            assert bus.received.wait(60), "the recorder never called recv"
            _overflow(rx, tx)
            stop.set()

        sender = threading.Thread(target=overflow_then_stop)
        sender.start()
        try:
            summary = record(bus, tmp_path / "r.mcap", stop_event=stop)
        finally:
            stop.set()
            sender.join()
        total = kernelq.read(SocketOnly(rx)).drops
    assert summary.kernel_drops is not None and 0 < summary.kernel_drops < total
    events = [r.decode() for r in iter_recorded(summary.path, topics=["/rig/events"])]
    fault = next(e for e in events if e.kind == "fault")
    assert f"kernel dropped {summary.kernel_drops} frame" in fault.text
    assert events[-1].kind == "stop"
    assert json.loads(events[-1].detail_json)["kernel_drops"] == summary.kernel_drops


def test_record_on_a_bus_without_socket_reports_none(tmp_path):
    bus = can.Bus(interface="virtual", channel=f"kq-none-{os.getpid()}")
    try:
        summary = record(bus, tmp_path / "r.mcap", duration=0.2)
    finally:
        bus.shutdown()
    assert summary.kernel_drops is None


def test_frames_queued_before_the_stop_are_written(tmp_path):
    channel = f"kq-drain-{os.getpid()}"
    rx, tx = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    try:
        for i in range(500):
            tx.send(can.Message(arbitration_id=0x181, data=i.to_bytes(4, "little"),
                                is_extended_id=False))
        stopped = threading.Event()
        stopped.set()  # stopped before the loop ever ran: only the final drain reads
        summary = record(rx, tmp_path / "r.mcap", stop_event=stopped)
    finally:
        rx.shutdown()
        tx.shutdown()
    assert summary.frames_written == 500
