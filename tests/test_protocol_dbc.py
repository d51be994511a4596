"""The DBC files: cantools loads and dumps them, IDs, value tables, comments, node IDs."""

from __future__ import annotations

import subprocess
import sys

import cantools
import pytest

from rig.errors import ConfigError, UnknownFrameError
from rig.protocol import DEFAULT_NODE_IDS, DEVICES, dbc_path, load_protocol
from rig.states import FaultCode, NmtCommand, NmtState

FUNCTION_CODES = {"nmt": 0x000, "emcy": 0x080, "sensors": 0x180, "command": 0x200,
                  "status": 0x280, "heartbeat": 0x700}
ROLES = list(FUNCTION_CODES)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.slow  # cantools' CLI in a process of its own, as a user runs it: ~1.7 s each
def test_cantools_dump_works(device: str) -> None:
    out = subprocess.run([sys.executable, "-m", "cantools", "dump", str(dbc_path(device))],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    for codec in load_protocol(device).codecs:
        assert codec.name in out.stdout


@pytest.mark.parametrize("device", DEVICES)
def test_every_signal_has_a_comment(device: str) -> None:
    db = cantools.database.load_file(str(dbc_path(device)))
    for message in db.messages:
        for sig in message.signals:
            assert sig.comment, f"{message.name}.{sig.name}"


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("role", ROLES)
def test_canopen_ids(device: str, role: str) -> None:
    node = DEFAULT_NODE_IDS[device]
    codec = getattr(load_protocol(device), role)
    assert codec.frame_id == FUNCTION_CODES[role] + (node if role != "nmt" else 0)


@pytest.mark.parametrize("device", DEVICES)
def test_e2e_only_on_cyclic_frames(device: str) -> None:
    proto = load_protocol(device)
    assert {c.name for c in proto.cyclic} == {proto.sensors.name, proto.command.name,
                                               proto.status.name}
    for codec in proto.cyclic:
        assert codec.signal_names[:2] == ("CRC", "Counter")


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("codec_role,signal,enum", [
    ("status", "NmtState", NmtState), ("heartbeat", "NmtState", NmtState),
    ("emcy", "FaultCode", FaultCode), ("nmt", "Command", NmtCommand)])
def test_value_tables_match_states(device: str, codec_role: str, signal: str, enum) -> None:
    choices = getattr(load_protocol(device), codec_role).choices[signal]
    assert sorted(choices) == sorted(int(e) for e in enum)


@pytest.mark.parametrize("device,signals", [
    ("hydraulic", {"sensors": {"Position", "P1", "P2"}, "command": {"SpoolCmd", "Enable", "ResetFault"}}),
    ("gyro", {"sensors": {"PosX", "PosY"}, "command": {"ForceX", "ForceY", "Enable", "ResetFault"}}),
    ("electrostatic", {"sensors": {"Gap", "Velocity"}, "command": {"Va", "Vb", "Enable", "ResetFault"}}),
])
def test_signal_names_of_the_contract(device: str, signals: dict) -> None:
    proto = load_protocol(device)
    for role, names in signals.items():
        assert set(getattr(proto, role).signal_names) - {"CRC", "Counter"} == names
    common = {"status": {"NmtState", "Enabled", "FailSafe", "FaultBits", "DeadlineMisses",
                         "WatchdogTrips"}, "heartbeat": {"NmtState"},
              "emcy": {"ErrorCode", "ErrorRegister", "FaultCode", "FaultValue", "Tick"},
              "nmt": {"Command", "NodeId"}}
    for role, names in common.items():
        assert set(getattr(proto, role).signal_names) - {"CRC", "Counter"} == names


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("node", [1, 7, 127])
def test_node_id_moves_node_relative_ids(device: str, node: int) -> None:
    proto = load_protocol(device, node_id=node)
    for role, code in FUNCTION_CODES.items():
        codec = getattr(proto, role)
        assert codec.frame_id == (code + node if role != "nmt" else 0)
        assert proto.by_id(codec.frame_id) is codec
        assert proto.database.get_message_by_frame_id(codec.frame_id).name == codec.name
    # E2E is computed over the moved ID: the same values give another CRC
    data = proto.sensors.encode({}, counter=1)
    if node != DEFAULT_NODE_IDS[device]:
        assert data[0] != load_protocol(device).sensors.encode({}, counter=1)[0]
        assert data[1:] == load_protocol(device).sensors.encode({}, counter=1)[1:]


def test_all_devices_share_one_bus_without_id_clash() -> None:
    ids = [c.frame_id for d in DEVICES for c in load_protocol(d).codecs if c.frame_id]
    assert len(ids) == len(set(ids))


@pytest.mark.parametrize("node", [0, 128, -1, 1.5])
def test_bad_node_id(node) -> None:
    with pytest.raises(ConfigError, match="node ID"):
        load_protocol("gyro", node_id=node)


def test_unknown_device() -> None:
    with pytest.raises(ConfigError, match="pneumatic"):
        load_protocol("pneumatic")


def test_unknown_frame_id_names_it() -> None:
    proto = load_protocol("hydraulic")
    with pytest.raises(UnknownFrameError, match="0x182"):
        proto.by_id(0x182)
    with pytest.raises(UnknownFrameError, match="0x7FF"):
        proto.decode(0x7FF, b"")


def test_protocols_are_cached() -> None:
    assert load_protocol("gyro") is load_protocol("gyro", node_id=2)
    assert load_protocol("gyro") is not load_protocol("gyro", node_id=3)
