"""The board's real-time loop in the SYNC cycle after a stall of the whole host, on fake time.

A host stall holds up every process at once: the board's and the SYNC producer's.  The
board's 1 ms clock then runs the ticks it missed back to back, in well under a period,
before the producer (just woken too) has sent its next SYNC.  Those catch-up ticks must not
age the SYNC cycle's watchdog, or the board trips on every stall longer than the watchdog
time although no SYNC was ever late from the board's point of view.  A producer that does
not come back must still trip it, within a watchdog time of on-time ticks.
"""

from __future__ import annotations

import can
from fake_host import StallingHost

from rig.nodes.device import DeviceFirmware, FirmwareConfig
from rig.protocol import load_protocol
from rig.realtime.clock import TickClock
from rig.realtime.loops import StopFlag, device_loop
from rig.registry import make_device
from rig.states import SYNC_COB_ID, FaultCode

MS = 1_000_000
STALL_AT = 100 * MS       # the host stalls here ...
STALL_NS = 30 * MS        # ... for longer than the 20 ms watchdog
WAKE_NS = MS // 5         # the producer's first SYNC after the stall comes this long after it


class Host(StallingHost):
    """Fake time and a bus: a master sending SYNC then a valid command every period.

    The board's process and the master stall together over [STALL_AT, STALL_AT + STALL_NS);
    ``master_back=False``: the master never sends again after the stall.
    """

    def __init__(self, master_back: bool = True, end_ns: int = 200 * MS) -> None:
        super().__init__(STALL_AT, STALL_NS)
        codec = load_protocol("gyro").command
        t, n = MS // 2, 0
        while t < end_ns:
            if STALL_AT <= t < STALL_AT + STALL_NS:
                t = STALL_AT + STALL_NS + WAKE_NS
                if not master_back:
                    break
            data = codec.encode({"ForceX": 0.0, "ForceY": 0.0, "Enable": 1, "ResetFault": 0},
                                counter=n % 15)
            self.queue.append((t, can.Message(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=False)))
            self.queue.append((t + MS // 10, can.Message(arbitration_id=codec.frame_id, data=data,
                                                         is_extended_id=False)))
            t, n = t + MS, n + 1


def _run(host: Host, fw: DeviceFirmware, ms: int = 180) -> dict:
    clock = TickClock(MS, now=host, wake_advance=False)
    return device_loop(host, fw, duration_s=ms / 1000, stop=StopFlag(), clock=clock,  # type: ignore[arg-type]
                       sleep=host.sleep)


def _board() -> DeviceFirmware:
    return DeviceFirmware(make_device("gyro", None), FirmwareConfig(auto_start=True, cycle="sync"))


def test_a_stall_of_the_whole_host_does_not_trip_the_sync_watchdog() -> None:
    host, fw = Host(), _board()
    report = _run(host, fw)
    assert fw.counters.syncs >= 140 and fw.enabled  # 180 ticks less the 30 ms stall
    assert report["timing"]["late_max_us"] >= STALL_NS / 1e3 - 1000  # the stall did happen
    assert fw.counters.watchdog_trips == 0, report["events"]
    assert FaultCode.WATCHDOG not in fw.faults


def test_the_same_stall_trips_a_board_that_counts_its_catch_up_ticks() -> None:
    # must fail: without the exemption, the same run trips (what the test above tells apart)
    host, fw = Host(), _board()
    tick = fw.tick
    fw.tick = lambda catch_up=False: tick(False)  # type: ignore[method-assign]
    report = _run(host, fw)
    assert fw.counters.watchdog_trips == 1, report["events"]
    assert any("no SYNC" in e for e in report["events"])


def test_a_producer_that_does_not_come_back_still_trips_it() -> None:
    host, fw = Host(master_back=False), _board()
    report = _run(host, fw)
    assert fw.counters.watchdog_trips == 1 and fw.fail_safe, report["events"]
    trip = next(e for e in report["events"] if "no SYNC" in e)
    tick = int(trip.split(":")[0].split()[1])
    # the stall's ticks do not count: the trip comes a watchdog time after the catch-up ends
    assert (STALL_AT + STALL_NS) // MS + 15 <= tick <= (STALL_AT + STALL_NS) // MS + 25, trip
