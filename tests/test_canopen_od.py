"""The boards' EDS files against their DBCs, the sans-IO SDO server, and CiA 301 rules in lockstep."""

from __future__ import annotations

import struct

import can
import canopen
import pytest
from hypothesis import given, settings, strategies as st

from rig.nodes import od as board_od
from rig.nodes.device import DeviceFirmware, FirmwareConfig
from rig.nodes.sdo import SdoServer
from rig import registry
from rig.protocol import DEVICES, load_database, load_protocol
from rig.states import NmtCommand, NmtState


def test_eds_files_are_what_the_generator_makes() -> None:
    assert board_od.main(["--check"]) == 0, "run python -m rig.nodes.od"


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("node_id", [None, 9])
def test_eds_pdos_match_the_dbc(device: str, node_id: int | None) -> None:
    proto = load_protocol(device, node_id=node_id)
    od = canopen.import_od(str(board_od.eds_path(device)), proto.node_id)
    db = load_database(device, node_id)
    for index in (0x1000, 0x1001, 0x1018):  # mandatory
        assert index in od
    assert od[0x1014].default == proto.emcy.frame_id
    assert od[0x1017].default == db.get_message_by_frame_id(proto.heartbeat.frame_id).cycle_time
    assert od[0x1200][1].default == 0x600 + proto.node_id
    for comm, mapping, codec in ((0x1400, 0x1600, proto.command), (0x1800, 0x1A00, proto.sensors),
                                 (0x1801, 0x1A01, proto.status)):
        assert od[comm][1].default == codec.frame_id
        message = db.get_message_by_frame_id(codec.frame_id)
        signals = {s.name: s for s in message.signals}
        offset, mapped = 0, []
        for sub in range(1, od[mapping][0].default + 1):
            value = od[mapping][sub].default
            index, subindex, bits = value >> 16, (value >> 8) & 0xFF, value & 0xFF
            if index >= 0x1000:
                var = od[index][subindex]
                sig = signals[var.name]
                assert (sig.start, sig.length) == (offset, bits), var.name
                assert (var.data_type in canopen.objectdictionary.SIGNED_TYPES) == sig.is_signed
                assert getattr(var, "factor", 1) == sig.scale
                mapped.append(var.name)
            else:
                # a dummy: BOOLEAN maps one bit, the others their type's size
                assert index in od and bits == (1 if index == 0x0001 else len(od[index]))
            offset += bits
        assert offset == 8 * message.length
        assert sorted(mapped) == sorted(signals)
        if comm >= 0x1800:
            assert od[comm][5].default == message.cycle_time


# -- the firmware in lockstep ---------------------------------------------------


def _firmware(device: str = "hydraulic", **config) -> DeviceFirmware:
    return DeviceFirmware(registry.make_device(device), FirmwareConfig(**config))


def _nmt(fw: DeviceFirmware, cs: NmtCommand) -> None:
    fw.on_message(can.Message(arbitration_id=0, data=bytes([cs, 0]), is_extended_id=False))


def _sdo(fw: DeviceFirmware, data: bytes) -> bytes | None:
    fw.on_message(can.Message(arbitration_id=0x600 + fw.node_id, data=data, is_extended_id=False))
    replies = [bytes(f.data) for f in fw.tick() if f.arbitration_id == 0x580 + fw.node_id]
    assert len(replies) <= 1
    return replies[0] if replies else None


@pytest.mark.parametrize("device", DEVICES)
def test_pdos_only_in_operational(device: str) -> None:
    fw = _firmware(device)
    pdo_ids = {fw.proto.sensors.frame_id, fw.proto.status.frame_id}
    seen = {}
    for state, cs in ((NmtState.PRE_OPERATIONAL, None), (NmtState.OPERATIONAL, NmtCommand.START),
                      (NmtState.STOPPED, NmtCommand.STOP),
                      (NmtState.PRE_OPERATIONAL, NmtCommand.ENTER_PRE_OPERATIONAL)):
        if cs is not None:
            _nmt(fw, cs)
        frames = [f for _ in range(300) for f in fw.tick()]
        assert fw.nmt == state
        seen[state, cs] = {f.arbitration_id for f in frames} & pdo_ids
    assert seen[NmtState.OPERATIONAL, NmtCommand.START] == pdo_ids
    assert all(not ids for key, ids in seen.items() if key[0] != NmtState.OPERATIONAL)


def test_reset_fault_held_without_a_fault_sends_no_emcy() -> None:
    fw = _firmware()
    fw.tick()
    _nmt(fw, NmtCommand.START)
    emcy = 0
    for k in range(200):
        fw.on_message(can.Message(arbitration_id=fw.proto.command.frame_id, is_extended_id=False,
                                  data=fw.proto.command.encode({"ResetFault": 1}, counter=k % 15)))
        emcy += sum(f.arbitration_id == fw.proto.emcy.frame_id for f in fw.tick())
    assert emcy == 0 and fw.counters.emcy_sent == 0


def test_sdo_heartbeat_time_sets_the_heartbeat_period() -> None:
    fw = _firmware()
    hb = fw.proto.heartbeat.frame_id
    assert sum(f.arbitration_id == hb for _ in range(1000) for f in fw.tick()) == 11  # boot-up + 10
    assert _sdo(fw, bytes([0x2B, 0x17, 0x10, 0, 25, 0, 0, 0])) == bytes([0x60, 0x17, 0x10, 0, 0, 0, 0, 0])
    assert sum(f.arbitration_id == hb for _ in range(1000) for f in fw.tick()) == 40
    assert _sdo(fw, bytes([0x40, 0x17, 0x10, 0, 0, 0, 0, 0]))[4:6] == (25).to_bytes(2, "little")


def test_sdo_segmented_transfers_and_aborts() -> None:
    fw = _firmware()
    fw.tick()
    # segmented upload of the device name
    reply = _sdo(fw, bytes([0x40, 0x08, 0x10, 0, 0, 0, 0, 0]))
    assert reply[0] == 0x41
    size, name, toggle = struct.unpack_from("<L", reply, 4)[0], b"", 0
    while True:
        seg = _sdo(fw, bytes([0x60 | toggle]) + bytes(7))
        assert seg[0] & 0x10 == toggle
        name += seg[1:8 - ((seg[0] >> 1) & 7)]
        toggle ^= 0x10
        if seg[0] & 1:
            break
    assert name == b"HydraulicBoard" and len(name) == size
    # segmented download of 2 bytes to 0x2000 (watchdog time)
    assert _sdo(fw, bytes([0x21, 0x00, 0x20, 0, 2, 0, 0, 0]))[0] == 0x60
    assert _sdo(fw, bytes([0x0B, 33, 0, 0, 0, 0, 0, 0]))[0] == 0x20
    assert fw.watchdog_ticks == 33

    def abort(data: bytes) -> int:
        reply = _sdo(fw, data)
        assert reply[0] == 0x80
        return struct.unpack_from("<L", reply, 4)[0]
    assert abort(bytes([0x60]) + bytes(7)) == 0x05040001                   # no transfer open
    assert abort(bytes([0x40, 0x00, 0x30, 0, 0, 0, 0, 0])) == 0x06020000   # no object
    assert abort(bytes([0x40, 0x00, 0x10, 1, 0, 0, 0, 0])) == 0x06090011   # no sub-index
    assert abort(bytes([0x23, 0x00, 0x10, 0, 1, 0, 0, 0])) == 0x06010002   # read-only
    assert abort(bytes([0x2B, 0x00, 0x20, 0, 0, 0, 0, 0])) == 0x06090030   # range
    assert abort(bytes([0x23, 0x00, 0x20, 0, 9, 0, 0, 0])) == 0x06070010   # length
    assert abort(bytes([0xC0, 0x08, 0x10, 0, 0, 0, 0, 0])) == 0x05040001   # block upload
    _sdo(fw, bytes([0x40, 0x08, 0x10, 0, 0, 0, 0, 0]))
    assert abort(bytes([0x70]) + bytes(7)) == 0x05030000                   # toggle
    assert _sdo(fw, bytes([0x40, 0x00, 0x10, 0])) is None                  # not 8 bytes: ignored


_INDICES = [0x1000, 0x1001, 0x1003, 0x1008, 0x1017, 0x1018, 0x1400, 0x1600, 0x1800, 0x1A01,
            0x2000, 0x2001, 0x2010, 0x2020, 0x2100, 0x2200, 0x0001, 0x3000, 0xFFFF]
_request = st.one_of(
    st.binary(min_size=0, max_size=8),
    st.builds(lambda cmd, ix, sub, rest: struct.pack("<BHB", cmd, ix, sub) + rest,
              st.integers(0, 255), st.sampled_from(_INDICES), st.integers(0, 16),
              st.binary(min_size=4, max_size=4)))


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(DEVICES), st.lists(_request, min_size=1, max_size=30))
def test_fuzz_sdo_server_always_replies_or_aborts(device: str, requests: list[bytes]) -> None:
    fw = _firmware(device)
    fw.tick()
    server = SdoServer(board_od.load_od(device, fw.node_id), board_od.BoardObjects(fw))
    for data in requests:
        reply = server.on_request(data)
        if len(data) != 8 or data[0] >> 5 == 4:
            assert reply is None  # ignored, or the client's own abort
            continue
        assert reply is not None and len(reply) == 8
        assert reply[0] >> 5 in (1, 2, 3, 0, 4)  # a server response or an abort (0x80)
    fw.tick()  # the board goes on
