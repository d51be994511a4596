"""python-canopen as the SYNC master of each board, the board in its own process on the embedded bus.

The master switches TPDO1 to transmission type 1 by SDO (read back, and as
``node.tpdo.read()`` sees it), starts the node, and sends SYNC with
``network.sync.start(0.001)``: the board sends exactly one TPDO1 per SYNC it
counted (0x2020 ``syncs``, read by SDO), none without SYNC, and the TPDOs decode
through the master's PDO map as through the DBC.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import canopen
import pytest

from conftest import wait_for
from firmware_sim import od as board_od
from rig.protocol import DEFAULT_NODE_IDS, DEVICES, load_database, load_protocol
from test_canopen_master import Recorder

pytestmark = pytest.mark.realtime
ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("device", DEVICES)
def test_canopen_sync_master_gets_one_tpdo_per_sync(device: str, tmp_path: Path, monkeypatch) -> None:
    run_dir = tmp_path / "rt"
    run_dir.mkdir(mode=0o700)  # the bus refuses a directory others may enter
    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(run_dir))
    channel = f"cosync-{device}-{os.getpid()}"
    n = DEFAULT_NODE_IDS[device]
    proto = load_protocol(device)
    message = load_database(device).get_message_by_frame_id(proto.sensors.frame_id)
    hb_id, tpdo1, tpdo2 = proto.heartbeat.frame_id, proto.sensors.frame_id, proto.status.frame_id
    rec = Recorder()
    network = canopen.Network()
    network.listeners.append(rec)
    network.connect(interface="hilrig", channel=channel)
    node = network.add_node(n, str(board_od.eds_path(device)))
    # the board boots device-clocked (0xFE): the master makes it synchronous
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli.main", "device", device, "--channel",
                             channel, "--realtime", "off", "--quiet"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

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
        # the SYNCs in flight answered (no TPDO1 for 0.1 s: bus timestamps are epoch seconds),
        # then none: the SYNCs stopped, so did TPDO1
        wait_for(lambda: time.time() - rec.since(start, tpdo1)[-1][0] > 0.1, "the last SYNC's TPDO1",
                 20.0, watch=[proc])
        assert quiet(tpdo1, 0.3) == 0
        syncs = node.sdo[0x2020]["syncs"].raw - syncs_before
        tpdos = rec.since(start, tpdo1)
        assert len(tpdos) == syncs >= 500                # exactly one per SYNC the board took
        assert len(received) == len(tpdos)
        for values, (_t, _id, data) in zip(received[:100], tpdos):
            assert values == message.decode(data, decode_choices=False, scaling=False)

        # back to the board's own clock: TPDO1 every 1 ms without SYNC
        node.sdo[0x1800][2].raw = 0xFE
        start = rec.mark()
        wait_for(lambda: len(rec.since(start, tpdo1)) >= 100, "device-clocked TPDO1 again", 30.0,
                 watch=[proc])
    finally:
        network.disconnect()
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
