"""The board's own 1 ms clock after a stall of the whole host, on fake time: the catch-up is paced.

A host stall holds up every process at once, the board's and the controller's.  Behind its clock,
the board used to run the ticks it missed back to back, each stepping its model on the one held
command (the controller, just woken too, had no time to answer), counting each as a deadline miss,
and a stall longer than the 20 ms watchdog tripped it.  Now each catch-up tick waits up to a period
for the command answering the sample before, as the SYNC producer paces its catch-up: the closed
loop goes on, the model's time lags the wall clock for a while.  A controller that does not answer
still costs a miss per tick, and still trips the watchdog; a stall of the controller alone (the
board on time) is not paced at all.
"""

from __future__ import annotations

import can
from fake_host import StallingHost

from rig.nodes.device import DeviceFirmware, FirmwareConfig
from rig.protocol import load_protocol
from rig.realtime.clock import TickClock
from rig.realtime.loops import StopFlag, device_loop
from rig.registry import make_device
from rig.states import FaultCode

MS = 1_000_000
STALL_AT = 100 * MS       # the host stalls here ...
STALL_NS = 30 * MS        # ... for longer than the 20 ms watchdog
ANSWER_NS = 300_000       # the controller's answer comes this long after the sample


class Host(StallingHost):
    """Fake time and a bus with a controller that answers each sample ``ANSWER_NS`` after it.

    The whole host stalls over [STALL_AT, STALL_AT + STALL_NS) (``stall``): the board's process
    wakes after it, and the controller answers no sample sent before its end sooner than
    ``ANSWER_NS`` after it.  The controller answers only in [answers_from, answers_until).
    """

    def __init__(self, *, stall: bool = True, answers_from: int = 0, answers_until: int | None = None) -> None:
        super().__init__(STALL_AT if stall else None, STALL_NS)
        self.answers_from, self.answers_until = answers_from, answers_until
        self.codec = load_protocol("hydraulic").command
        self.sensors_id = load_protocol("hydraulic").sensors.frame_id
        self.n = 0

    def send(self, msg: can.Message) -> None:
        if msg.arbitration_id != self.sensors_id:
            return
        at = self.ns + ANSWER_NS
        if self.stall_at is not None and self.ns < STALL_AT + STALL_NS and at >= STALL_AT:
            at = max(at, STALL_AT + STALL_NS + ANSWER_NS)  # the controller was held up too
        if at < self.answers_from or (self.answers_until is not None and at >= self.answers_until):
            return
        data = self.codec.encode({"SpoolCmd": 0.0, "Enable": 1, "ResetFault": 0}, counter=self.n % 15)
        self.n += 1
        self.queue.append((at, can.Message(arbitration_id=self.codec.frame_id, data=data,
                                           is_extended_id=False)))
        self.queue.sort(key=lambda e: e[0])


def _run(host: Host, ms: int = 180) -> tuple[DeviceFirmware, dict]:
    fw = DeviceFirmware(make_device("hydraulic", None), FirmwareConfig(auto_start=True))
    clock = TickClock(MS, now=host, wake_advance=False)
    report = device_loop(host, fw, duration_s=ms / 1000, stop=StopFlag(), clock=clock,  # type: ignore[arg-type]
                         sleep=host.sleep)
    return fw, report


def test_quiet_host_no_misses() -> None:
    fw, report = _run(Host(stall=False))
    assert fw.counters.commands_ok >= 178 and fw.counters.deadline_misses == 0, report["events"]


def test_a_stall_of_the_whole_host_is_caught_up_in_closed_loop() -> None:
    host = Host()
    fw, report = _run(host)
    assert report["timing"]["late_max_us"] >= STALL_NS / 1e3 - 1000  # the stall did happen
    assert fw.counters.ticks == 180 and fw.enabled and not fw.fail_safe, report["events"]
    assert fw.counters.watchdog_trips == 0 and FaultCode.WATCHDOG not in fw.faults, report["events"]
    # every catch-up tick took the command of the sample before it: one miss, the tick the stall cut
    assert fw.counters.deadline_misses <= 1, fw.counters
    assert fw.counters.commands_ok >= 178


def test_a_controller_that_does_not_answer_after_the_stall_still_trips_the_watchdog() -> None:
    host = Host(answers_until=STALL_AT)
    fw, report = _run(host)
    assert fw.counters.watchdog_trips == 1 and fw.fail_safe, report["events"]
    assert fw.counters.deadline_misses >= 20


def test_a_stopped_controller_with_the_board_on_time_is_not_waited_for() -> None:
    # no host stall: the board keeps its clock (no tick more than a period late) and counts a miss
    # per tick without a command until its watchdog trips, 20 ticks on
    host = Host(stall=False, answers_until=50 * MS)
    fw, report = _run(host, ms=100)
    assert report["timing"]["late_max_us"] < 1000, report["timing"]
    assert fw.counters.watchdog_trips == 1 and fw.fail_safe
    trip = next(e for e in report["events"] if "watchdog" in e.lower())
    assert 68 <= int(trip.split(":")[0].split()[1]) <= 72, trip


def test_back_to_back_catch_up_trips_on_the_same_stall(monkeypatch) -> None:
    # must fail: the board that does not wait for the loop (the catch-up before) trips on this stall
    monkeypatch.setattr("rig.realtime.loops.await_answer", lambda *args: None)
    fw, report = _run(Host())
    assert fw.counters.watchdog_trips == 1 and fw.fail_safe, report["events"]
    assert fw.counters.deadline_misses >= 20
