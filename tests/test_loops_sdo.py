"""The board's own clock serves SDO requests after the tick's frames, on fake time."""

from __future__ import annotations

import can
from fake_host import StallingHost

from rig.nodes.device import DeviceFirmware, FirmwareConfig
from rig.protocol import load_protocol
from rig.realtime.clock import TickClock
from rig.realtime.loops import StopFlag, device_loop
from rig.registry import make_device

MS = 1_000_000


class Host(StallingHost):
    """No stall; what is sent is kept with its (fake) time."""

    def __init__(self) -> None:
        super().__init__(None, 0)
        self.timed: list[tuple[int, can.Message]] = []

    def send(self, msg: can.Message) -> None:
        super().send(msg)
        self.timed.append((self.ns, msg))


def test_an_sdo_request_is_answered_after_the_ticks_frames() -> None:
    """A master's request that came while the board slept waits for the tick's TPDO to go out: the
    tick starts on time, the reply follows in the same period (before, it went first)."""
    fw = DeviceFirmware(make_device("hydraulic", None), FirmwareConfig(auto_start=True))
    host = Host()
    upload = bytes([0x40, 0x18, 0x10, 0x01, 0, 0, 0, 0])  # 0x1018 sub 1, the vendor ID
    host.queue.append((50 * MS + 300_000, can.Message(arbitration_id=0x600 + fw.node_id, data=upload,
                                                      is_extended_id=False)))
    clock = TickClock(MS, now=host, wake_advance=False)
    device_loop(host, fw, duration_s=0.06, stop=StopFlag(), clock=clock,  # type: ignore[arg-type]
                sleep=host.sleep)
    sensors_id = load_protocol("hydraulic").sensors.frame_id
    at, reply = next((i, m) for i, (_, m) in enumerate(host.timed) if m.arbitration_id == 0x580 + fw.node_id)
    tick_ns = host.timed[at][0]
    same_tick = [m.arbitration_id for ns, m in host.timed if ns == tick_ns]
    assert 50 * MS < tick_ns <= 52 * MS
    assert same_tick.index(sensors_id) < same_tick.index(0x580 + fw.node_id), [hex(i) for i in same_tick]
    assert reply.data[0] == 0x43 and bytes(reply.data[1:4]) == upload[1:4]  # an expedited 4-byte answer
