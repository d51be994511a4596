"""python-can's bus contract on the embedded bus (issue 15, Build 1).

The options python-can's own tools pass to any interface are taken and ignored; a typo of
the rig's own is refused.  Timestamps are epoch seconds.  Errors are python-can's: a bus that
cannot open is ``can.CanInitializationError``, a dead one ``can.CanOperationError``, so the
``except can.CanError`` of the fault wrapper and of the recorder fire on it.
"""

from __future__ import annotations

import datetime
import logging
import os
import signal
import subprocess
import sys
import threading
import time

import can
import pytest

from rig.bus.embedded import wire
from rig.bus.embedded.client import PYTHON_CAN_GENERIC, EmbeddedBus
from rig.errors import BusError, ConfigError

from conftest import ROOT, wait_for

EPOCH_ULP = 2.0 ** -22  # a float of epoch seconds (1.7e9) resolves 2**-22 s


@pytest.fixture
def rt(tmp_path, monkeypatch):
    path = tmp_path / "rt"
    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(path))
    return path


def _serve(channel: str, timing: str) -> subprocess.Popen:
    """A server in the foreground (its pid is ours to kill), once it listens."""
    proc = subprocess.Popen([sys.executable, "-m", "rig.bus.embedded.server", "--channel",
                             channel, "--timing", timing, "--linger", "0.3"],
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    wait_for(lambda: wire.socket_path(channel).exists(), "the bus server's socket", 20.0,
             watch=[proc])
    return proc


def _kill(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)


def test_python_can_tool_options_are_ignored_at_debug_level(rt, caplog):
    """can.cli passes single_handle=True to every bus; config files add bit-timing keys."""
    assert {"single_handle", "app_name", "f_clock", "nom_brp", "state"} <= PYTHON_CAN_GENERIC
    with caplog.at_level(logging.DEBUG, logger="rig.bus.embedded.client"):
        bus = can.Bus(interface="hilrig", channel="k", timing="ideal", single_handle=True,
                      app_name="CANalyzer", f_clock=8_000_000, linger=0.3)
    try:
        assert isinstance(bus, EmbeddedBus)
        assert any(r.levelno == logging.DEBUG and "single_handle" in r.getMessage()
                   for r in caplog.records)
        assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    finally:
        bus.shutdown()


@pytest.mark.parametrize("typo,meant", [("recieve_own_messages", "receive_own_messages"),
                                        ("bitrat", "bitrate"), ("lingr", "linger")])
def test_a_misspelled_option_is_refused_with_the_nearest_name(rt, typo, meant):
    with pytest.raises(ConfigError, match=f"{typo} \\(did you mean {meant}\\?\\)"):
        EmbeddedBus("k", **{typo: 1})


def test_timestamps_are_epoch_seconds_and_sof_shares_the_offset(rt):
    tx = EmbeddedBus("k", bitrate=125_000, linger=0.3)
    rx = EmbeddedBus("k", linger=0.3)
    try:
        before = time.time()
        tx.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(8)))
        msg = rx.recv(10)  # 10 s: delivered in ms even on a loaded machine
        after = time.time()
        assert msg is not None
        assert before - EPOCH_ULP <= msg.sof_timestamp <= msg.timestamp <= after + EPOCH_ULP
        assert datetime.datetime.fromtimestamp(msg.timestamp).year >= 2025
        from rig.bus.bitlen import message_bits
        bit_time = message_bits(msg).duration_s(125_000, None)
        assert msg.timestamp - msg.sof_timestamp == pytest.approx(bit_time, abs=EPOCH_ULP)
        assert abs(rx.epoch_offset - (time.time() - time.monotonic())) < 0.01
    finally:
        tx.shutdown()
        rx.shutdown()


@pytest.mark.parametrize("timing", ["ideal", "bitrate"])
def test_every_node_stamps_a_frame_with_the_same_float(nodes, timing):
    """The server hands its epoch offset to every node: two processes receiving one frame
    give bit-identical timestamps (a recorder and a live viewer must agree with each other)."""
    from conftest import std
    a = nodes(channel="t", timing=timing)
    nodes.ready(a)  # its server is up with this timing before the others join
    b, tx = nodes(channel="t"), nodes(channel="t")
    nodes.ready(b, tx)
    tx.do("send", [std(0x100 + k) for k in range(20)])
    for n in (a, b):
        n.do("recv", [20, 20.0])
    assert len(a.rx) == len(b.rx) == 20
    assert [(r[0], r[7], r[8]) for r in a.rx] == [(r[0], r[7], r[8]) for r in b.rx]


def test_a_bus_that_cannot_open_is_can_initialization_error(rt):
    with pytest.raises(can.CanInitializationError, match="rig bus serve") as info:
        EmbeddedBus("nobody", start_server=False)
    assert isinstance(info.value, BusError) and "\n" not in str(info.value)


@pytest.mark.parametrize("timing", ["ideal", "bitrate"])
def test_receive_on_a_dead_bus_is_can_operation_error(rt, timing):
    server = _serve("d", timing)
    bus = EmbeddedBus("d", start_server=False)
    try:
        _kill(server)
        with pytest.raises(can.CanOperationError) as info:
            bus.recv(30)  # the socket closes at the kill: at once
        assert isinstance(info.value, BusError) and "\n" not in str(info.value)
        if timing == "bitrate":  # a send meets the dead server's FIFO (EPIPE)
            with pytest.raises(can.CanOperationError):
                for _ in range(1000):  # the first send may still land in the socket buffer
                    bus.send(can.Message(arbitration_id=1, is_extended_id=False))
    finally:
        if server.poll() is None:
            _kill(server)
        bus.shutdown()


def test_the_fault_wrapper_timer_survives_a_dead_bus(rt):
    """A delayed frame sent after the bus died is lost, as on a real bus; the timer goes on."""
    from rig.faults.bus import FaultBus
    from rig.faults.specs import FaultInjector, parse_fault_flag

    server = _serve("f", "bitrate")
    bus = FaultBus(EmbeddedBus("f", start_server=False),
                   tx=FaultInjector([parse_fault_flag("delay:delay=0.01")]))
    try:
        _kill(server)
        for k in range(50):  # enough that some reach the dead socket (EPIPE)
            bus.send(can.Message(arbitration_id=0x10 + k, is_extended_id=False))
            wait_for(lambda: not bus._heap, "the timer sending the delayed frame", 10.0)
        assert bus._timer.is_alive()
        with pytest.raises(can.CanOperationError):  # what the timer's sends met
            bus._bus.send(can.Message(arbitration_id=0x7F, is_extended_id=False))
    finally:
        if server.poll() is None:
            _kill(server)
        bus.shutdown()


def test_the_recorder_writes_a_fault_event_when_the_bus_dies(rt, tmp_path):
    from rig.recording.reader import Truncation, iter_recorded
    from rig.recording.node import record
    from rig.recording.signals import SignalDecoders
    from rig.recording.topics import EVENTS_TOPIC

    server = _serve("r", "ideal")
    bus = EmbeddedBus("r", start_server=False)
    out = tmp_path / "r.mcap"
    failure: list[BaseException] = []

    def run() -> None:
        try:
            record(bus, out, decoders=SignalDecoders([]))
        except BaseException as exc:  # noqa: BLE001 - the test looks at it
            failure.append(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        wait_for(lambda: out.exists() and out.stat().st_size > 0, "the recording file", 20.0)
        _kill(server)
        thread.join(30)
        assert not thread.is_alive(), "the recorder did not end when its bus died"
        assert failure and isinstance(failure[0], BusError), failure
        kinds = [r.decode().kind for r in iter_recorded(out, topics=[EVENTS_TOPIC],
                                                        truncation=Truncation.STOP)]
        assert kinds[0] == "start" and "fault" in kinds
    finally:
        if server.poll() is None:
            _kill(server)
        bus.shutdown()
