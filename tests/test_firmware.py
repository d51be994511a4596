"""The generic board firmware in lockstep: states, watchdog, fail-safe, EMCY, heartbeat."""

from __future__ import annotations

import can
import pytest

from rig.nodes.device import DeviceFirmware, FirmwareConfig
from rig import registry
from rig.protocol import load_protocol, protect
from rig.states import EMCY_ERROR_CODE, FaultCode, NmtCommand, NmtState, faults_from_bits

DEVICES = registry.DEVICES


class Spy:
    """Wraps a device and records what the firmware does to its output."""

    def __init__(self, device) -> None:
        self._d = device
        self.name, self.dt = device.name, device.dt
        self.applied: list[dict] = []
        self.fail_safes = 0

    def reset(self): self._d.reset()
    def step(self): self._d.step()
    def sense(self): return self._d.sense()
    def limit_faults(self): return self._d.limit_faults()
    def truth(self): return self._d.truth()

    def apply(self, command):
        self.applied.append(dict(command))
        self._d.apply(command)

    def fail_safe(self):
        self.fail_safes += 1
        self._d.fail_safe()


class Master:
    """Plays the controller: NMT and command frames with a running E2E counter."""

    def __init__(self, device: str) -> None:
        self.proto = load_protocol(device)
        self.seq = 0

    def nmt(self, cs: NmtCommand, node: int | None = None) -> can.Message:
        data = self.proto.nmt.encode({"Command": int(cs), "NodeId": self.proto.node_id if node is None else node})
        return can.Message(arbitration_id=0, data=data, is_extended_id=False)

    def command(self, enable: bool = True, reset: bool = False, **values: float) -> can.Message:
        payload = {"Enable": int(enable), "ResetFault": int(reset), **values}
        data = self.proto.command.encode(payload, counter=self.seq)
        self.seq += 1
        return can.Message(arbitration_id=self.proto.command.frame_id, data=data, is_extended_id=False)


def make(device: str, **cfg) -> tuple[DeviceFirmware, Spy, Master]:
    spy = Spy(registry.make_device(device))
    return DeviceFirmware(spy, FirmwareConfig(**cfg)), spy, Master(device)


def ids(frames: list[can.Message]) -> list[int]:
    return [f.arbitration_id for f in frames]


def started(device: str, **cfg):
    fw, spy, m = make(device, **cfg)
    fw.tick()
    fw.on_message(m.nmt(NmtCommand.START))
    return fw, spy, m


@pytest.mark.parametrize("device", DEVICES)
def test_boot_then_pre_operational_sends_no_process_data(device):
    fw, _, m = make(device)
    first = fw.tick()
    hb = [f for f in first if f.arbitration_id == fw.proto.heartbeat.frame_id]
    assert fw.proto.heartbeat.decode(bytes(hb[0].data))["NmtState"] == NmtState.BOOT_UP
    assert fw.nmt == NmtState.PRE_OPERATIONAL
    frames = [f for _ in range(50) for f in fw.tick()]
    assert fw.proto.sensors.frame_id not in ids(frames)


@pytest.mark.parametrize("device", DEVICES)
def test_operational_sends_sensors_every_tick_heartbeat_and_status_at_10_hz(device):
    fw, _, _ = started(device)
    frames = [f for _ in range(1000) for f in fw.tick()]
    assert ids(frames).count(fw.proto.sensors.frame_id) == 1000
    assert ids(frames).count(fw.proto.heartbeat.frame_id) == 10
    assert ids(frames).count(fw.proto.status.frame_id) == 10
    hb = [fw.proto.heartbeat.decode(bytes(f.data)) for f in frames
          if f.arbitration_id == fw.proto.heartbeat.frame_id]
    assert all(h["NmtState"] == NmtState.OPERATIONAL for h in hb)


@pytest.mark.parametrize("device", DEVICES)
def test_nmt_for_another_node_is_ignored_and_stop_silences_process_data(device):
    fw, _, m = make(device)
    fw.tick()
    fw.on_message(m.nmt(NmtCommand.START, node=fw.node_id + 10))
    assert fw.nmt == NmtState.PRE_OPERATIONAL
    fw.on_message(m.nmt(NmtCommand.START, node=0))  # 0 = all nodes
    assert fw.nmt == NmtState.OPERATIONAL
    fw.on_message(m.nmt(NmtCommand.STOP))
    frames = [f for _ in range(20) for f in fw.tick()]
    assert fw.nmt == NmtState.STOPPED and fw.proto.sensors.frame_id not in ids(frames)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("watchdog", [5, 20, 50])
def test_watchdog_trips_after_the_configured_time_within_one_tick(device, watchdog):
    fw, spy, m = started(device, watchdog_ticks=watchdog)
    for _ in range(10):  # enabled, commanded every tick
        fw.tick()
        fw.on_message(m.command())
    assert fw.enabled and not fw.fail_safe
    last_cmd_tick = fw.counters.ticks
    trip_tick, emcy = None, None
    for _ in range(watchdog + 10):
        k = fw.counters.ticks
        for f in fw.tick():
            if f.arbitration_id == fw.proto.emcy.frame_id and trip_tick is None:
                trip_tick, emcy = k, fw.proto.emcy.decode(bytes(f.data))
    assert trip_tick is not None
    assert abs((trip_tick - last_cmd_tick) - watchdog) <= 1
    assert emcy["FaultCode"] == FaultCode.WATCHDOG
    assert emcy["ErrorCode"] == EMCY_ERROR_CODE[FaultCode.WATCHDOG]
    assert fw.fail_safe and not fw.enabled and spy.fail_safes >= 1
    status = fw.status_values()
    assert status["FailSafe"] == 1 and FaultCode.WATCHDOG in faults_from_bits(status["FaultBits"])


@pytest.mark.parametrize("device", DEVICES)
def test_fail_safe_is_latched_until_reset_fault(device):
    fw, spy, m = started(device, watchdog_ticks=5)
    fw.tick()
    fw.on_message(m.command())
    for _ in range(10):
        fw.tick()
    assert fw.fail_safe
    n_applied = len(spy.applied)
    for _ in range(5):  # Enable alone does not bring it back
        fw.on_message(m.command())
        fw.tick()
    assert fw.fail_safe and len(spy.applied) == n_applied
    fw.on_message(m.command(reset=True))
    out = fw.tick()
    emcy = [fw.proto.emcy.decode(bytes(f.data)) for f in out if f.arbitration_id == fw.proto.emcy.frame_id]
    assert not fw.fail_safe and fw.enabled
    assert emcy and emcy[-1]["FaultCode"] == FaultCode.NONE and emcy[-1]["ErrorCode"] == 0


@pytest.mark.parametrize("device", DEVICES)
def test_missed_command_holds_the_previous_one_and_counts_a_miss(device):
    fw, spy, m = started(device)
    fw.tick()
    fw.on_message(m.command())
    fw.tick()
    fw.on_message(m.command())
    fw.tick()  # applies the second command
    applied = len(spy.applied)
    fw.tick()  # no command arrived in time
    assert fw.counters.deadline_misses == 1 and len(spy.applied) == applied
    assert not fw.fail_safe


@pytest.mark.parametrize("device", DEVICES)
def test_corrupt_commands_are_not_applied_and_raise_an_e2e_emcy(device):
    fw, spy, m = started(device, e2e_error_limit=3)
    fw.tick()
    emcys = []
    for _ in range(4):
        good = m.command()
        bad = bytearray(good.data)
        bad[-1] ^= 0x10
        fw.on_message(can.Message(arbitration_id=good.arbitration_id, data=bytes(bad), is_extended_id=False))
        emcys += [fw.proto.emcy.decode(bytes(f.data)) for f in fw.tick()
                  if f.arbitration_id == fw.proto.emcy.frame_id]
    assert spy.applied == [] and fw.counters.e2e_errors == 4
    assert [e["FaultCode"] for e in emcys] == [FaultCode.E2E]


def test_command_out_of_range_raises_its_emcy():
    fw, _, m = started("hydraulic")
    fw.tick()
    cmd = fw.proto.command
    raw = protect(cmd.frame_id, bytes([0, 0x10]) + (-32768).to_bytes(2, "little", signed=True), m.seq)
    fw.on_message(can.Message(arbitration_id=cmd.frame_id, data=raw, is_extended_id=False))
    out = fw.tick()
    emcy = [fw.proto.emcy.decode(bytes(f.data)) for f in out if f.arbitration_id == fw.proto.emcy.frame_id]
    assert fw.counters.range_errors == 1 and emcy[0]["FaultCode"] == FaultCode.COMMAND_RANGE


@pytest.mark.parametrize("device", DEVICES)
def test_garbage_frames_never_raise(device):
    import random
    fw, _, _ = started(device)
    rng = random.Random(1)
    for _ in range(2000):
        fid = rng.choice([0, fw.proto.command.frame_id, rng.randrange(0x800)])
        data = bytes(rng.getrandbits(8) for _ in range(rng.randrange(9)))
        fw.on_message(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        if rng.random() < 0.1:
            fw.tick()
    assert fw.counters.bad_frames + fw.counters.e2e_errors > 0


@pytest.mark.parametrize("device", DEVICES)
def test_controller_believes_only_intact_status_frames(device):
    from rig.nodes.controller import ControllerNode
    fw, _, _ = started(device)
    node = ControllerNode(device, registry.make_controller(device))
    status = [f for _ in range(200) for f in fw.tick() if f.arbitration_id == fw.proto.status.frame_id]
    good, corrupt = status[0], bytearray(status[1].data)
    corrupt[2] ^= 0x01  # NmtState's low bit: the CRC catches it
    node.on_message(good)
    believed = dict(node.device_state)
    node.on_message(can.Message(arbitration_id=good.arbitration_id, data=bytes(corrupt), is_extended_id=False))
    assert node.device_state == believed and node.counters.status_e2e_errors == 1


def _sensor_frames(device: str, n: int) -> list[can.Message]:
    fw, _, _ = started(device)
    sid = fw.proto.sensors.frame_id
    return [f for _ in range(n) for f in fw.tick() if f.arbitration_id == sid]


@pytest.mark.parametrize("late_receiver", [False, True])
def test_a_loss_is_told_from_a_late_frame_by_the_bus_times_not_the_receivers(late_receiver):
    """Eight sensor frames lost on the bus, then the next: 9 ms of bus time since the last one
    taken, so a loss, not a late frame, however soon after it a receiver behind the bus takes it
    (``now``); lockstep and the replay of a recording, which have only the bus times, decide so."""
    from rig.nodes.controller import ControllerNode
    frames = _sensor_frames("hydraulic", 20)
    node = ControllerNode("hydraulic", registry.make_controller("hydraulic"))
    t0 = 1.8e9  # epoch seconds, as the buses stamp
    for k in range(5):
        frame = can.Message(arbitration_id=frames[k].arbitration_id, data=frames[k].data,
                            is_extended_id=False, timestamp=t0 + k * 1e-3)
        assert node.on_message(frame, now=100.0 + k * 1e-3)
    after = frames[4 + 9]  # frames 5..12 never came
    now = 100.0 + 4e-3 + (1e-4 if late_receiver else 9e-3)
    answered = node.on_message(can.Message(arbitration_id=after.arbitration_id, data=after.data,
                                           is_extended_id=False, timestamp=t0 + 13e-3), now=now)
    assert answered and node.counters.sensor_stale == 0 and node.counters.sensor_lost == 8
    # one of the eight, come now: late on the bus, whenever it is taken
    old = frames[8]
    assert node.on_message(can.Message(arbitration_id=old.arbitration_id, data=old.data,
                                       is_extended_id=False, timestamp=t0 + 13.2e-3),
                           now=now + 1e-4) == []
    assert node.counters.sensor_stale == 1
