"""Fuzz: random frames (any ID, DLC, payload) at the codecs and at both nodes.

No exception escapes; every bad frame on a node's own IDs is counted exactly once;
frames of other nodes change nothing.
"""

from __future__ import annotations

import can
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from rig.nodes.device import DeviceFirmware, FirmwareConfig
from rig import registry
from rig.nodes.controller import ControllerConfig, ControllerNode
from rig.errors import FrameError
from rig.protocol import load_protocol
from rig.protocol.e2e import COUNTER_MODULUS, e2e_crc

DEVICES = registry.DEVICES
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

frames = st.builds(
    lambda fid, ext, data, remote: can.Message(arbitration_id=fid if ext else fid & 0x7FF, data=data,
                                               is_extended_id=ext, is_remote_frame=remote, check=False),
    st.integers(0, 0x1FFFFFFF), st.booleans(), st.binary(min_size=0, max_size=8),
    st.sampled_from([False, False, False, True]))
# frames on the IDs the nodes own, where the interesting bugs are
own = st.builds(lambda dev, which, data: (dev, which, data), st.sampled_from(DEVICES),
                st.sampled_from(["command", "sensors", "nmt", "heartbeat", "status", "emcy"]),
                st.binary(min_size=0, max_size=8))


def _e2e_valid(fid: int, data: bytes) -> bool:
    return len(data) >= 2 and e2e_crc(fid, data) == data[0] and data[1] & 0x0F < COUNTER_MODULUS


def _nodes(dev: str) -> tuple[DeviceFirmware, ControllerNode]:
    fw = DeviceFirmware(registry.make_device(dev), FirmwareConfig(auto_start=True))
    fw.tick()
    node = ControllerNode(dev, registry.make_controller(dev), ControllerConfig())
    return fw, node


def _fw_errors(fw: DeviceFirmware) -> int:
    return fw.counters.bad_frames + fw.counters.e2e_errors


def _ctl_errors(node: ControllerNode) -> int:
    return node.counters.bad_frames + node.counters.sensor_crc_errors


@FUZZ
@given(dev=st.sampled_from(DEVICES), data=st.binary(min_size=0, max_size=8))
def test_codecs_raise_only_frame_error(dev, data):
    proto = load_protocol(dev)
    for codec in (proto.command, proto.sensors, proto.status, proto.heartbeat, proto.emcy, proto.nmt):
        try:
            values = codec.decode(data)
        except FrameError as exc:
            assert f"{codec.frame_id:03X}" in str(exc).upper()  # the message names the frame
        else:
            assert len(data) == codec.length and isinstance(values, dict)


@FUZZ
@given(item=own)
def test_bad_frames_on_own_ids_are_counted_once(item):
    dev, which, data = item
    fw, node = _nodes(dev)
    codec = getattr(fw.proto, which)
    msg = can.Message(arbitration_id=codec.frame_id, data=data, is_extended_id=False, check=False)
    before_fw, before_ctl = _fw_errors(fw), _ctl_errors(node)
    fw.on_message(msg)
    node.on_message(msg, now=0.0)
    fw.tick()
    d_fw, d_ctl = _fw_errors(fw) - before_fw, _ctl_errors(node) - before_ctl
    protected = which in ("command", "sensors", "status")
    intact = (_e2e_valid(codec.frame_id, data) if protected else True) and len(data) == codec.length
    receiver = {"command": "fw", "nmt": "fw", "sensors": "ctl", "heartbeat": "ctl", "status": "ctl",
                "emcy": "ctl"}[which]
    if not intact and which != "status":  # the controller does not E2E-check the status frame
        assert (d_fw, d_ctl) == ((1, 0) if receiver == "fw" else (0, 1))
    if receiver == "fw":
        assert d_ctl == 0
    else:
        assert d_fw == 0


@FUZZ
@given(batch=st.lists(frames, min_size=1, max_size=40))
def test_random_traffic_never_raises(batch):
    for dev in DEVICES:
        fw, node = _nodes(dev)
        own_ids = {c.frame_id for c in (fw.proto.command, fw.proto.sensors, fw.proto.nmt,
                                        fw.proto.heartbeat, fw.proto.status, fw.proto.emcy)}
        own_ids.add(0x080)  # SYNC: every board listens to it, and counts one of a wrong length
        for i, msg in enumerate(batch):
            foreign = msg.is_extended_id or msg.is_remote_frame or msg.arbitration_id not in own_ids
            before = (_fw_errors(fw), _ctl_errors(node), fw.counters.commands_ok, node.counters.sensor_ok)
            fw.on_message(msg)
            node.on_message(msg, now=i * 1e-3)
            if foreign:  # another node's frame: a real board ignores it
                assert (_fw_errors(fw), _ctl_errors(node), fw.counters.commands_ok,
                        node.counters.sensor_ok) == before
            for out in fw.tick():
                node.on_message(out, now=i * 1e-3)
            node.poll(i * 1e-3)


@pytest.mark.parametrize("dev", DEVICES)
def test_wrong_dlc_with_valid_crc_is_counted(dev):
    """A frame that passes E2E but has the wrong length: bad frame, not a crash."""
    fw, node = _nodes(dev)
    for codec, count in ((fw.proto.command, lambda: fw.counters.bad_frames),
                         (fw.proto.sensors, lambda: node.counters.bad_frames)):
        short = bytearray(codec.length - 1 if codec.length > 2 else codec.length + 1)
        short[1] = 3
        short[0] = e2e_crc(codec.frame_id, bytes(short))
        before = count()
        msg = can.Message(arbitration_id=codec.frame_id, data=bytes(short), is_extended_id=False)
        fw.on_message(msg)
        node.on_message(msg, now=0.0)
        assert count() == before + 1
