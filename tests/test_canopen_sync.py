"""The SYNC-driven cycle and the controller as CANopen master, in lockstep (deterministic).

The board samples and sends TPDO1 on each SYNC (transmission type 1), applies
the command of the cycle at the next SYNC, and its watchdog trips on missing
SYNCs; the controller configures the board by SDO (written, read back,
checked) before its NMT start, and times the heartbeat out from the EDS.
"""

from __future__ import annotations

import math
import struct

import can
import numpy as np
import pytest

from rig.nodes import od as board_od
from rig.nodes.device import DeviceFirmware, FirmwareConfig
from rig import registry
from rig.nodes.controller import ControllerConfig, ControllerNode
from rig.states import SYNC_COB_ID
from rig.faults.specs import FaultInjector, FaultKind, FaultSpec
from rig.sim.lockstep import run_lockstep
from rig.metrics import tracking_indices
from rig.protocol import DEVICES
from rig.states import FaultCode, NmtCommand, NmtState

DURATION = {"hydraulic": 2.0, "gyro": 2.0, "electrostatic": 5.0}  # model seconds: 2000, 2000, 500 ticks


def _indices(r) -> dict[str, float]:
    return tracking_indices(r.device, r.t, r.monitor, r.commands, skip=0.0)


def _within(a: dict[str, float], b: dict[str, float], rel: float) -> None:
    assert a.keys() == b.keys() and a
    for key in a:
        assert a[key] == pytest.approx(b[key], rel=rel), key


@pytest.mark.parametrize("device", DEVICES)
def test_sync_cycle_tracks_as_the_device_clocked_cycle(device: str) -> None:
    device_clocked = run_lockstep(device, duration=DURATION[device])
    synced = run_lockstep(device, duration=DURATION[device], cycle="sync")
    configured = run_lockstep(device, duration=DURATION[device], cycle="sync", configure=True)
    # one SYNC per tick is the device's 1 ms clock: the same loop, sample for sample
    assert len(synced.k) == len(device_clocked.k) > 0
    for key in device_clocked.monitor:
        assert np.array_equal(synced.monitor[key], device_clocked.monitor[key]), key
    _within(_indices(synced), _indices(device_clocked), 0.10)
    # switched to SYNC by the master's SDO: 6 more model steps before the start, same indices
    assert configured.firmware.sync_mode and configured.node.configured
    _within(_indices(configured), _indices(device_clocked), 0.10)
    for r in (synced, configured):
        c = r.firmware.counters
        assert c.syncs >= len(r.k) and c.watchdog_trips == 0 and c.deadline_misses == 0


@pytest.mark.parametrize("device", DEVICES)
def test_lost_syncs_the_loop_holds(device: str) -> None:
    """1 % of SYNCs dropped: the board skips those cycles, the loop's indices stay within 10 %."""
    reference = run_lockstep(device, duration=DURATION[device], cycle="sync")
    faults = FaultInjector([FaultSpec(FaultKind.DROP, ids=frozenset({SYNC_COB_ID}), rate=0.01)], seed=3)
    lossy = run_lockstep(device, duration=DURATION[device], cycle="sync", faults=faults)
    dropped = sum(1 for i in faults.log if i.kind == FaultKind.DROP)
    assert dropped > 0
    assert lossy.firmware.counters.syncs == reference.firmware.counters.syncs - dropped
    assert lossy.firmware.counters.watchdog_trips == 0  # one SYNC missing is 2 ms, not 20
    _within(_indices(lossy), _indices(reference), 0.10)


def _fw(cycle: str = "sync", **config) -> DeviceFirmware:
    fw = DeviceFirmware(registry.make_device("hydraulic"), FirmwareConfig(cycle=cycle, **config))
    fw.tick()
    fw.on_message(can.Message(arbitration_id=0, data=bytes([NmtCommand.START, 0]), is_extended_id=False))
    return fw


def _sync(fw: DeviceFirmware, data: bytes = b"") -> list[can.Message]:
    fw.on_message(can.Message(arbitration_id=0x080, data=data, is_extended_id=False))
    return fw.drain()


def _command(fw: DeviceFirmware, k: int, **values: float) -> None:
    fw.on_message(can.Message(arbitration_id=fw.proto.command.frame_id, is_extended_id=False,
                              data=fw.proto.command.encode({"Enable": 1, **values}, counter=k % 15)))


def test_tpdo_on_each_sync_only() -> None:
    fw = _fw()
    sensors, hb = fw.proto.sensors.frame_id, fw.proto.heartbeat.frame_id
    timer = [f for _ in range(300) for f in fw.tick()]
    assert sensors not in {f.arbitration_id for f in timer}        # no SYNC: no TPDO1
    assert sum(f.arbitration_id == hb for f in timer) == 3          # the clock keeps the heartbeat
    assert [f.arbitration_id for f in _sync(fw)] == [sensors]       # one TPDO1, at once
    assert [f.arbitration_id for f in _sync(fw, b"\x07")] == [sensors]  # a counter byte (0x1019)
    assert _sync(fw, bytes(8)) == [] and fw.counters.bad_frames == 1  # not a SYNC's length
    fw.set_tpdo_type(3)                                             # every 3rd SYNC
    assert [len(_sync(fw)) for _ in range(6)] == [0, 0, 1, 0, 0, 1]


def test_command_of_the_cycle_acts_at_the_next_sync() -> None:
    fw = _fw()
    applied: list[float] = []
    apply = fw.device.apply
    fw.device.apply = lambda cmd: (applied.append(cmd["SpoolCmd"]), apply(cmd))  # type: ignore[method-assign]
    _sync(fw)
    _command(fw, 0, SpoolCmd=0.25)
    for _ in range(3):
        fw.tick()  # the 1 ms clock does not act on it
    assert applied == []
    _sync(fw)
    assert applied == [pytest.approx(0.25, abs=1e-4)]  # the command's 16-bit resolution


@pytest.mark.parametrize("device_clocked_first", [False, True])
def test_missing_syncs_trip_the_watchdog(device_clocked_first: bool) -> None:
    fw = _fw("device" if device_clocked_first else "sync", watchdog_ticks=20)
    if device_clocked_first:
        fw.set_tpdo_type(1)  # the master's SDO write, as in rig run --cycle sync
    emcy = fw.proto.emcy.frame_id
    for k in range(50):  # a healthy SYNC cycle: SYNC, TPDO, command
        _sync(fw)
        _command(fw, k)
        assert not [f for f in fw.tick() if f.arbitration_id == emcy]
    assert fw.enabled
    # the SYNCs stop; commands keep coming: the watchdog trips on the SYNC after 20 ms
    out = []
    for k in range(50, 80):
        _command(fw, k)
        out += fw.tick()
    trips = [fw.proto.emcy.decode(bytes(f.data)) for f in out if f.arbitration_id == emcy]
    assert [(e["FaultCode"], e["FaultValue"]) for e in trips] == [(int(FaultCode.WATCHDOG), 20.0)]
    assert fw.fail_safe and not fw.enabled and fw.counters.watchdog_trips == 1
    assert any("no SYNC for 20 ms" in text for _k, text in fw.events)


def test_transmission_type_by_sdo() -> None:
    fw = _fw("device")

    def sdo(data: bytes) -> bytes:
        fw.on_message(can.Message(arbitration_id=0x600 + fw.node_id, data=data, is_extended_id=False))
        (reply,) = [bytes(f.data) for f in fw.drain() if f.arbitration_id == 0x580 + fw.node_id]
        return reply

    def write(index: int, sub: int, value: int) -> bytes:
        return sdo(bytes([0x2F]) + struct.pack("<HB", index, sub) + bytes([value, 0, 0, 0]))

    def read(index: int, sub: int) -> int:
        return sdo(bytes([0x40]) + struct.pack("<HB", index, sub) + bytes(4))[4]

    assert (read(0x1800, 2), read(0x1400, 2), fw.sync_mode) == (0xFE, 0xFE, False)
    assert write(0x1800, 2, 1)[0] == 0x60
    assert (read(0x1800, 2), read(0x1400, 2), fw.sync_mode) == (1, 1, True)
    for bad in (0, 241, 0xFC, 0xFD):  # acyclic, reserved, RTR-only: not offered
        reply = write(0x1800, 2, bad)
        assert reply[0] == 0x80 and struct.unpack_from("<L", reply, 4)[0] == 0x06090030, bad
    assert read(0x1800, 2) == 1
    assert write(0x1801, 2, 1)[0] == 0x80  # TPDO2 (status) stays event-driven
    assert write(0x1800, 2, 0xFF)[0] == 0x60 and not fw.sync_mode
    assert read(0x1005, 0) == 0x80  # COB-ID SYNC (consumer)
    fw.on_message(can.Message(arbitration_id=0, data=bytes([NmtCommand.RESET_NODE, 0]), is_extended_id=False))
    fw.tick()
    assert fw.tpdo_type == 0xFE  # a reset restores the power-on value


@pytest.mark.parametrize("device", DEVICES)
def test_sync_and_emcy_are_told_apart(device: str) -> None:
    """SYNC is exactly 0x080; an EMCY (0x080 + node) of any node is neither a SYNC nor ours."""
    fw = DeviceFirmware(registry.make_device(device), FirmwareConfig(cycle="sync"))
    fw.tick()
    fw.on_message(can.Message(arbitration_id=0, data=bytes([NmtCommand.START, 0]), is_extended_id=False))
    for node in range(1, 128):
        fw.on_message(can.Message(arbitration_id=0x080 + node, data=bytes(8), is_extended_id=False))
        fw.on_message(can.Message(arbitration_id=0x080 + node, data=b"", is_extended_id=False))
    fw.on_message(can.Message(arbitration_id=0x080, data=b"", is_extended_id=True))  # extended: not SYNC
    assert fw.counters.syncs == 0 and fw.drain() == []
    assert len(_sync(fw)) == 1 and fw.counters.syncs == 1
    node = ControllerNode(device, registry.make_controller(device), ControllerConfig(cycle="sync"))
    assert node.sync().arbitration_id == 0x080 and node.sync().dlc == 0
    node.on_message(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False, timestamp=0.0))
    assert node.counters.emcy == [] and node.counters.bad_frames == 0
    emcy = fw.proto.emcy
    node.on_message(can.Message(arbitration_id=emcy.frame_id, is_extended_id=False, timestamp=0.0,
                                data=emcy.encode({"ErrorCode": 0x8130, "ErrorRegister": 0x81,
                                                  "FaultCode": int(FaultCode.WATCHDOG),
                                                  "FaultValue": 20.0, "Tick": 1})))
    assert node.counters.emcy == [(int(FaultCode.WATCHDOG), 20.0)]


@pytest.mark.parametrize("device", DEVICES)
def test_master_configures_the_board_by_sdo_read_back(device: str) -> None:
    cfg = FirmwareConfig(watchdog_ticks=35, heartbeat_ticks=40)
    r = run_lockstep(device, duration=0.05, cycle="sync", configure=True, firmware_config=cfg,
                     keep_frames=True)
    node, fw = r.node, r.firmware
    assert node.readback == {"0x1017": 40, "0x2000": 35, "0x1800.2": 1}
    assert (fw.heartbeat_ms, fw.watchdog_ticks, fw.tpdo_type) == (40, 35, 1)
    assert node.configured and not node.config_error and fw.nmt == NmtState.OPERATIONAL
    assert node.heartbeat_timeout_s == pytest.approx(40 * 3.5 / 1000)
    # the NMT start only after the last read back
    ids = [m.arbitration_id for m in r.frames]
    sdo_rx, nmt = 0x580 + fw.node_id, fw.proto.nmt.frame_id
    last_reply = max(i for i, f in enumerate(ids) if f == sdo_rx)
    assert ids.index(nmt) > last_reply and ids.count(0x600 + fw.node_id) == 6
    assert any("configured by SDO" in text for _t, text in node.events)


def test_master_refuses_a_board_that_does_not_take_its_settings(monkeypatch) -> None:
    """A value read back different from the one written: no NMT start, the error said."""
    real = DeviceFirmware.set_heartbeat_ms
    monkeypatch.setattr(DeviceFirmware, "set_heartbeat_ms", lambda fw, ms: real(fw, ms + 1))
    r = run_lockstep("hydraulic", duration=0.05, cycle="sync", configure=True)
    assert "0x1017 reads back 101, 100 written" in r.node.config_error
    assert r.firmware.nmt == NmtState.PRE_OPERATIONAL and len(r.k) == 0


def test_master_reports_an_sdo_abort() -> None:
    node = ControllerNode("hydraulic", registry.make_controller("hydraulic"),
                          ControllerConfig(cycle="sync", configure=True, watchdog_ms=0))
    fw = DeviceFirmware(registry.make_device("hydraulic"))
    t = 0.0
    pending = [r for f in fw.tick() for r in node.on_message(f, now=t)]
    for _ in range(10):
        t += 0.001
        for f in pending:
            fw.on_message(f)
        pending = [r for f in fw.drain() for r in node.on_message(f, now=t)]
    assert "write of 0x2000 aborted 0x06090030" in node.config_error
    assert fw.nmt == NmtState.PRE_OPERATIONAL


def test_master_waits_for_a_board_not_yet_up_and_configures_it_after_its_reset() -> None:
    node = ControllerNode("hydraulic", registry.make_controller("hydraulic"),
                          ControllerConfig(cycle="sync", configure=True))
    first = node.start()
    assert first[0].arbitration_id == 0x601  # nobody answers: the board is not up
    t, retries = 0.0, []
    while t < 3.0:
        retries += node.poll(t)
        t += 0.01
    assert len(retries) == 3 and not node.config_error  # never heard: no error, it waits
    fw = DeviceFirmware(registry.make_device("hydraulic"))
    pending: list[can.Message] = []
    for _ in range(40):  # boot-up, configuration, NMT start, then an NMT reset
        t += 0.001
        out = fw.tick()
        if node.configured and fw.nmt == NmtState.OPERATIONAL and not getattr(node, "_reset_sent", False):
            node._reset_sent = True  # type: ignore[attr-defined]
            out.append(can.Message(arbitration_id=0, data=bytes([NmtCommand.RESET_NODE, 0]),
                                   is_extended_id=False))
        for f in pending:
            fw.on_message(f)
        pending = [r for f in out + fw.drain() for r in node.on_message(f, now=t)]
        for f in out:
            if f.arbitration_id == 0:
                fw.on_message(f)
    # configured twice: once at its boot-up, again after the reset restored its power-on values
    assert sum("configured by SDO" in text for _t, text in node.events) == 2
    assert fw.tpdo_type == 1 and fw.nmt == NmtState.OPERATIONAL


def test_heartbeat_timeout_from_the_eds() -> None:
    od = board_od.load_od("hydraulic", 1)
    plain = ControllerNode("hydraulic", registry.make_controller("hydraulic"))
    assert plain.heartbeat_timeout_s == pytest.approx(od[0x1017].default * 3.5 / 1000)
    fast = ControllerNode("hydraulic", registry.make_controller("hydraulic"),
                          ControllerConfig(configure=True, heartbeat_ms=20))
    assert fast.heartbeat_timeout_s == pytest.approx(0.070)
    off = ControllerNode("hydraulic", registry.make_controller("hydraulic"),
                         ControllerConfig(configure=True, heartbeat_ms=0))
    assert off.heartbeat_timeout_s is None
    # in lockstep: heartbeats stop at 0.3 s; lost 70 ms later (the producer time x 3.5)
    faults = FaultInjector([FaultSpec(FaultKind.DROP, ids=frozenset({0x701}), start=0.3)])
    r = run_lockstep("hydraulic", duration=0.5, cycle="sync", configure=True, faults=faults,
                     firmware_config=FirmwareConfig(heartbeat_ticks=20))
    (lost,) = [t for t, text in r.node.events if text == "device heartbeat lost"]
    assert lost == pytest.approx(0.28 + 0.070, abs=0.0025)
    assert math.isclose(r.node.heartbeat_timeout_s, 0.070)


def test_master_ignores_the_reply_to_a_request_sent_as_the_board_booted() -> None:
    """The first write is answered after the boot-up restarted the configuration: no error."""
    node = ControllerNode("hydraulic", registry.make_controller("hydraulic"),
                          ControllerConfig(cycle="sync", configure=True))
    fw = DeviceFirmware(registry.make_device("hydraulic"))
    boot = fw.tick()                                   # boot-up and PRE-OPERATIONAL heartbeats
    (first,) = node.start()                            # sent before the master read them
    fw.on_message(first)
    stale = fw.drain()                                 # its reply, still on its way
    pending = [r for f in boot for r in node.on_message(f, now=0.0)]  # boot-up: start over
    assert [bytes(f.data)[:4] for f in pending] == [bytes(first.data)[:4]]
    pending += [r for f in stale for r in node.on_message(f, now=0.0)]
    for k in range(20):
        for f in pending:
            fw.on_message(f)
        pending = [r for f in fw.drain() + fw.tick() for r in node.on_message(f, now=0.001 * k)]
    assert not node.config_error and node.configured
    assert node.readback == {"0x1017": 100, "0x2000": 20, "0x1800.2": 1}
    assert fw.nmt == NmtState.OPERATIONAL and fw.sync_mode
