"""python-canopen as the SYNC master of each board, the board in its own process on the embedded bus.

The master switches TPDO1 to transmission type 1 by SDO (read back, and as
``node.tpdo.read()`` sees it), starts the node, and sends SYNC with
``network.sync.start(0.001)``: the board sends exactly one TPDO1 per SYNC it
counted (0x2020 ``syncs``, read by SDO), none without SYNC, and the TPDOs decode
through the master's PDO map as through the DBC.
"""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from conftest import wait_for
from rig.protocol import DEVICES, load_database, load_protocol
from test_canopen_master import start_board, stop_board

pytestmark = pytest.mark.realtime


@pytest.mark.parametrize("device", DEVICES)
def test_canopen_sync_master_gets_one_tpdo_per_sync(device: str, tmp_path: Path, monkeypatch) -> None:
    proto = load_protocol(device)
    message = load_database(device).get_message_by_frame_id(proto.sensors.frame_id)
    hb_id, tpdo1, tpdo2 = proto.heartbeat.frame_id, proto.sensors.frame_id, proto.status.frame_id
    # the board boots device-clocked (0xFE): the master makes it synchronous
    network, node, rec, proc = start_board(device, "cosync", tmp_path, monkeypatch)

    def heartbeat_seen(start: int, state: int, what: str) -> None:
        # a heartbeat every 100 ms; 20 s is for a loaded machine
        wait_for(lambda: any(f[2][:1] == bytes([state]) for f in rec.since(start, hb_id)), what, 20.0,
                 watch=[proc])

    def quiet(frame_id: int, seconds: float) -> int:
        start = rec.mark()
        threading.Event().wait(seconds)  # a window: at 1 kHz a TPDO would come hundreds of times
        return len(rec.since(start, frame_id))

    received: list[dict[str, int]] = []
    try:
        node.sdo.RESPONSE_TIMEOUT = 5.0  # a loaded machine's board answers late, not never
        heartbeat_seen(0, 127, "a PRE-OPERATIONAL heartbeat")
        assert node.sdo[0x1800][2].raw == 0xFE
        node.sdo[0x1800][2].raw = 1                      # TPDO1 on every SYNC
        assert node.sdo[0x1800][2].raw == 1 and node.sdo[0x1400][2].raw == 1
        assert node.sdo[0x1005].raw == 0x80              # it consumes SYNC on 0x080
        node.tpdo.read()
        assert node.tpdo[1].trans_type == 1 and node.tpdo[2].trans_type == 0xFE
        node.tpdo[1].add_callback(lambda m: received.append(
            {v.od.name: v.raw for v in m if v.index >= 0x1000}))

        start = rec.mark()
        node.nmt.state = "OPERATIONAL"
        heartbeat_seen(start, 5, "an OPERATIONAL heartbeat")
        assert quiet(tpdo1, 0.3) == 0                    # no SYNC, no TPDO1
        assert rec.since(start, tpdo2)                   # TPDO2 (event timer 100 ms) goes on

        syncs_before = node.sdo[0x2020]["syncs"].raw
        start = rec.mark()
        network.sync.start(0.001)
        try:
            wait_for(lambda: len(rec.since(start, tpdo1)) >= 500, "500 synchronous TPDO1", 60.0,
                     watch=[proc])
        finally:
            network.sync.stop()
        # The SDO reply queues behind every SYNC the board had received (a loaded board works
        # off a backlog), so each count read is matched by the TPDOs recorded before its reply.
        syncs_stopped = node.sdo[0x2020]["syncs"].raw
        tpdos = rec.since(start, tpdo1)
        assert len(tpdos) == syncs_stopped - syncs_before >= 500  # exactly one per SYNC taken
        # then, over a 0.3 s window, none (but for one SYNC the producer's thread may send
        # after its stop), counted up to the next SDO reply
        quiet(tpdo1, 0.3)
        late_syncs = node.sdo[0x2020]["syncs"].raw - syncs_stopped
        late = len(rec.since(start, tpdo1)) - len(tpdos)
        assert late == late_syncs <= 1
        assert len(received) == len(tpdos) + late     # the master's PDO map got every one
        for values, (_t, _id, data) in zip(received[:100], tpdos):
            assert values == message.decode(data, decode_choices=False, scaling=False)

        # back to the board's own clock: TPDO1 every 1 ms without SYNC
        node.sdo[0x1800][2].raw = 0xFE
        start = rec.mark()
        wait_for(lambda: len(rec.since(start, tpdo1)) >= 100, "device-clocked TPDO1 again", 30.0,
                 watch=[proc])
    finally:
        stop_board(network, proc)
