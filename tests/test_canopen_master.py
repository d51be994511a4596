"""python-canopen as the master of each board, the board in its own process on the embedded bus.

NMT through every state (PDOs only in OPERATIONAL), SDO upload of every object of the EDS,
download of every writable one taking effect, abort codes, the EMCY history in 0x1003, and
the PDO mapping read by SDO decoding the PDOs on the bus as the DBC does.
"""

from __future__ import annotations

import os
import signal
import statistics
import subprocess
import sys
import threading
from pathlib import Path

import can
import canopen
import pytest

from conftest import wait_for
from rig.nodes import od as board_od
from rig.protocol import DEFAULT_NODE_IDS, DEVICES, load_database, load_protocol
from rig.states import EMCY_ERROR_CODE, FaultCode

pytestmark = pytest.mark.realtime
ROOT = Path(__file__).resolve().parents[1]


class Recorder(can.Listener):
    """Every frame the master's bus receives: (bus timestamp, ID, data)."""

    def __init__(self) -> None:
        self.frames: list[tuple[float, int, bytes]] = []
        self._lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            self.frames.append((msg.timestamp, msg.arbitration_id, bytes(msg.data)))

    def since(self, start: int, frame_id: int) -> list[tuple[float, int, bytes]]:
        with self._lock:
            return [f for f in self.frames[start:] if f[1] == frame_id]

    def mark(self) -> int:
        with self._lock:
            return len(self.frames)


def start_board(device: str, name: str, tmp_path: Path, monkeypatch,
                ) -> tuple[canopen.Network, canopen.RemoteNode, Recorder, subprocess.Popen]:
    """``rig device DEVICE`` in its own process on a private bus, and a canopen master on it."""
    run_dir = tmp_path / "rt"
    run_dir.mkdir(mode=0o700)  # the bus refuses a directory others may enter
    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(run_dir))
    channel = f"{name}-{device}-{os.getpid()}"
    rec = Recorder()
    network = canopen.Network()
    network.listeners.append(rec)
    network.connect(interface="hilrig", channel=channel)
    node = network.add_node(DEFAULT_NODE_IDS[device], str(board_od.eds_path(device)))
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli.main", "device", device, "--channel",
                             channel, "--realtime", "off", "--quiet"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    return network, node, rec, proc


def stop_board(network: canopen.Network, proc: subprocess.Popen) -> None:
    network.disconnect()
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _abort_code(fn) -> int:
    with pytest.raises(canopen.SdoAbortedError) as info:
        fn()
    return info.value.code


@pytest.mark.parametrize("device", DEVICES)
def test_canopen_master_drives_the_board(device: str, tmp_path: Path, monkeypatch) -> None:
    proto = load_protocol(device)
    db = load_database(device)
    hb_id, tpdo1, tpdo2, emcy_id = (proto.heartbeat.frame_id, proto.sensors.frame_id,
                                    proto.status.frame_id, proto.emcy.frame_id)
    network, node, rec, proc = start_board(device, "co", tmp_path, monkeypatch)

    def state_seen(start: int, state: int, what: str) -> int:
        """Wait for a heartbeat of ``state`` after frame ``start``; the frame index after it."""
        def seen() -> int:
            for i, f in enumerate(rec.frames[start:], start=start):
                if f[1] == hb_id and f[2][:1] == bytes([state]):
                    return i + 1
            return 0
        # the device's heartbeat comes every 100 ms (20 ms later); 20 s is for a loaded machine
        return wait_for(seen, what, 20.0, watch=[proc])

    def no_pdos_for(seconds: float) -> int:
        start = rec.mark()
        threading.Event().wait(seconds)  # a window: at 1 kHz a PDO would come hundreds of times
        return len(rec.since(start, tpdo1)) + len(rec.since(start, tpdo2))

    try:
        # boot-up, then PRE-OPERATIONAL: no PDO at all
        after_boot = state_seen(0, 0, "the boot-up message")
        after_preop = state_seen(after_boot, 127, "a PRE-OPERATIONAL heartbeat")
        assert not rec.since(0, tpdo1) and not rec.since(0, tpdo2)
        assert no_pdos_for(0.3) == 0

        # every object of the EDS uploads; the constants are the EDS's values
        uploaded = {}
        for obj in node.object_dictionary.values():
            subs = [obj] if isinstance(obj, canopen.objectdictionary.ODVariable) else obj.values()
            for var in subs:
                if var.index < 0x1000:
                    continue  # the dummy-mapping data types are not objects to read
                if var.index == 0x1003 and var.subindex > 0:
                    continue  # only as many as the history holds (below)
                raw = node.sdo.upload(var.index, var.subindex)
                uploaded[(var.index, var.subindex)] = var.decode_raw(raw)
                if var.access_type == "const":
                    assert uploaded[(var.index, var.subindex)] == var.default, (hex(var.index), var.subindex)
        assert uploaded[(0x1000, 0)] == 0 and uploaded[(0x1001, 0)] == 0
        assert uploaded[(0x1018, 2)] == board_od.board(device).product_code
        assert uploaded[(0x1008, 0)] == db.nodes[1].name  # segmented (more than 4 bytes)
        assert uploaded[(0x1014, 0)] == emcy_id and uploaded[(0x1017, 0)] == 100
        assert (uploaded[(0x1400, 1)], uploaded[(0x1800, 1)], uploaded[(0x1801, 1)]) == \
            (proto.command.frame_id, tpdo1, tpdo2)
        assert uploaded[(0x1003, 0)] == 0

        # abort codes
        assert _abort_code(lambda: node.sdo.upload(0x3000, 0)) == 0x06020000
        assert _abort_code(lambda: node.sdo.download(0x1000, 0, b"\1\0\0\0")) == 0x06010002
        assert _abort_code(lambda: node.sdo.download(0x2000, 0, b"\0\0")) == 0x06090030
        assert _abort_code(lambda: node.sdo.download(0x1017, 0, b"\1")) == 0x06070010
        assert _abort_code(lambda: node.sdo.download(0x1003, 0, b"\1")) == 0x06090030

        # 0x1017 sets the heartbeat period measured on the bus; medians of tick-counted
        # periods: lateness of single ticks under load moves single intervals, not the median
        def period_ms(start: int, count: int) -> float:
            wait_for(lambda: len(rec.since(start, hb_id)) >= count + 1, f"{count} heartbeats",
                     30.0, watch=[proc])
            t = [f[0] for f in rec.since(start, hb_id)][1:]
            return 1000 * statistics.median(b - a for a, b in zip(t, t[1:]))
        assert 60 < period_ms(after_preop, 5) < 250
        node.sdo.download(0x1017, 0, (20).to_bytes(2, "little"))
        assert node.sdo.upload(0x1017, 0) == (20).to_bytes(2, "little")
        assert 10 < period_ms(rec.mark(), 15) < 60

        # the mapping read by SDO matches the DBC: COB-IDs, and the PDOs decode alike (below)
        node.tpdo.read()
        node.rpdo.read()
        assert (node.tpdo[1].cob_id, node.tpdo[2].cob_id, node.rpdo[1].cob_id) == \
            (tpdo1, tpdo2, proto.command.frame_id)

        # OPERATIONAL: both TPDOs
        start = rec.mark()
        node.nmt.state = "OPERATIONAL"
        state_seen(start, 5, "an OPERATIONAL heartbeat")
        wait_for(lambda: len(rec.since(start, tpdo1)) >= 200 and len(rec.since(start, tpdo2)) >= 2,
                 "TPDO1 and TPDO2 in OPERATIONAL", 30.0, watch=[proc])
        for pdo_map, frame_id in ((node.tpdo[1], tpdo1), (node.tpdo[2], tpdo2)):
            message = db.get_message_by_frame_id(frame_id)
            for _t, _id, data in rec.since(start, frame_id)[:50]:
                # the network's thread writes every received TPDO into the map under this lock
                with pdo_map.receive_condition:
                    pdo_map.data = bytearray(data)
                    ours = {v.od.name: v.raw for v in pdo_map if v.index >= 0x1000}  # not dummies
                    phys = {v.od.name: v.phys for v in pdo_map if v.index >= 0x1000}
                assert ours == message.decode(data, decode_choices=False, scaling=False)
                assert phys == pytest.approx(message.decode(data, decode_choices=False))

        # 0x2000 watchdog time: one enabling command, then none: the watchdog EMCY after 50 ms
        node.sdo.download(0x2000, 0, (50).to_bytes(2, "little"))
        assert node.sdo.upload(0x2000, 0) == (50).to_bytes(2, "little")
        counter = 0

        def command(**values: float) -> None:
            nonlocal counter
            network.send_message(proto.command.frame_id, proto.command.encode(values, counter=counter))
            counter = (counter + 1) % 15
        start = rec.mark()
        command(Enable=1)
        wait_for(lambda: rec.since(start, emcy_id), "the watchdog EMCY", 20.0, watch=[proc])
        emcy = proto.emcy.decode(rec.since(start, emcy_id)[0][2])
        assert emcy["ErrorCode"] == EMCY_ERROR_CODE[FaultCode.WATCHDOG]
        assert emcy["FaultValue"] == 50.0  # ticks without a command when it tripped
        assert node.emcy.log and node.emcy.log[-1].code == EMCY_ERROR_CODE[FaultCode.WATCHDOG]

        # the EMCY history
        assert node.sdo["Pre-defined error field"][0].raw == 1
        assert node.sdo.upload(0x1003, 1) == \
            (EMCY_ERROR_CODE[FaultCode.WATCHDOG] | FaultCode.WATCHDOG << 16).to_bytes(4, "little")
        assert _abort_code(lambda: node.sdo.upload(0x1003, 2)) == 0x08000024
        assert node.sdo.upload(0x1001, 0) != b"\0"

        # ResetFault held: one error-reset EMCY, not one per command
        start = rec.mark()
        for _ in range(40):
            command(ResetFault=1)
            threading.Event().wait(0.002)
        wait_for(lambda: rec.since(start, emcy_id), "the error-reset EMCY", 20.0, watch=[proc])
        threading.Event().wait(0.2)  # the device has had every command for many ticks
        resets = [proto.emcy.decode(f[2]) for f in rec.since(start, emcy_id)]
        assert [e["ErrorCode"] for e in resets] == [0]

        # 0x2001 E2E error limit: 3 corrupt commands make the E2E EMCY
        node.sdo.download(0x2001, 0, b"\3")
        start = rec.mark()
        for _ in range(3):
            bad = bytearray(proto.command.encode({"Enable": 0}, counter=counter))
            bad[0] ^= 0xFF
            network.send_message(proto.command.frame_id, bytes(bad))
        wait_for(lambda: rec.since(start, emcy_id), "the E2E EMCY", 20.0, watch=[proc])
        e2e = proto.emcy.decode(rec.since(start, emcy_id)[0][2])
        assert e2e["ErrorCode"] == EMCY_ERROR_CODE[FaultCode.E2E] and e2e["FaultValue"] == 3.0

        # 0x1003 sub 0 := 0 clears the history
        assert node.sdo.upload(0x1003, 0) == b"\2"
        node.sdo.download(0x1003, 0, b"\0")
        assert node.sdo.upload(0x1003, 0) == b"\0"

        # STOPPED: no PDO, no SDO
        start = rec.mark()
        node.nmt.state = "STOPPED"
        state_seen(start, 4, "a STOPPED heartbeat")
        assert no_pdos_for(0.3) == 0
        node.sdo.RESPONSE_TIMEOUT = 0.5
        with pytest.raises(canopen.SdoCommunicationError):
            node.sdo.upload(0x1000, 0)

        # PRE-OPERATIONAL again: SDO, no PDO
        start = rec.mark()
        node.nmt.state = "PRE-OPERATIONAL"
        state_seen(start, 127, "a PRE-OPERATIONAL heartbeat")
        assert no_pdos_for(0.3) == 0
        node.sdo.RESPONSE_TIMEOUT = 5.0
        assert node.sdo.upload(0x1000, 0) == b"\0\0\0\0"

        # both resets: boot-up, settings back to their power-on values
        for reset in ("RESET COMMUNICATION", "RESET"):
            start = rec.mark()
            node.nmt.state = reset
            state_seen(start, 0, f"the boot-up message after {reset}")
            assert node.sdo.upload(0x1017, 0) == (100).to_bytes(2, "little")
        assert not rec.since(start, tpdo1)
    finally:
        stop_board(network, proc)
