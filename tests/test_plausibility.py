"""The board's own sensor plausibility checks, and the firmware's reaction (EMCY 7, fail-safe)."""

from __future__ import annotations

import pytest

from rig.nodes.device import DeviceFirmware, FirmwareConfig
from firmware_sim.plausibility import SensorPlausibility
from firmware_sim.sensor_faults import FaultySensors, SensorFault, SensorFaultKind
from rig import registry
from rig.states import FaultCode, NmtCommand
from test_firmware import Master  # tests/ is on sys.path under pytest


def test_jump_and_frozen_values_are_flagged_once_moving():
    p = SensorPlausibility({"x": 0.05}, stuck_ticks=3)
    assert p.check({"x": 0.5}) == "" and p.check({"x": 0.5}) == ""  # never moved: not stuck
    assert p.check({"x": 0.51}) == ""
    assert [p.check({"x": 0.51}) for _ in range(3)][-1].startswith("x frozen")
    assert p.check({"x": 0.7}).startswith("x jumped")


@pytest.mark.parametrize("device", registry.DEVICES)
def test_noise_free_closed_loop_raises_no_false_alarm(device):
    from rig.sim.lockstep import run_lockstep
    r = run_lockstep(device, ticks=3000)
    assert FaultCode.SENSOR not in r.firmware.faults and not r.firmware.fail_safe


@pytest.mark.parametrize("kind, value, noise", [(SensorFaultKind.STUCK, 0.0, True),
                                                (SensorFaultKind.NOISE, 0.02, False)])
def test_injected_sensor_fault_trips_emcy_7_and_fail_safe(kind, value, noise):
    dev = FaultySensors(registry.make_device("hydraulic", options={"noise": noise}),
                        [SensorFault(kind, "Position", 0.05, 0.2, value)], seed=1)
    fw = DeviceFirmware(dev, FirmwareConfig())
    m = Master("hydraulic")
    fw.tick()
    fw.on_message(m.nmt(NmtCommand.START))
    emcy = []
    for _ in range(300):
        out = fw.tick()
        fw.on_message(m.command(SpoolCmd=0.01))
        emcy += [fw.proto.emcy.decode(bytes(f.data)) for f in out if f.arbitration_id == fw.proto.emcy.frame_id]
    assert [e["FaultCode"] for e in emcy][:1] == [FaultCode.SENSOR]
    assert fw.fail_safe and not fw.enabled
