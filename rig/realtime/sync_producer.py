"""The SYNC producer: a node of its own that sends SYNC (0x080) on the 1 kHz clock, nothing else.

On a CANopen network the SYNC producer is one node with its own timer; the
boards' synchronous PDOs follow it whatever the master's application does.
So a stall of the controller process (a page fault, a preempted interpreter)
holds back its commands, which the board's watchdog covers, but not the
cycle: the board goes on sampling and sending its TPDO on every SYNC.

The loop sleeps to each deadline and, after its SYNC, reads and drops what
reached its queue (every frame reaches every member of the bus; unread, the
queue would fill): one wake-up per period, not one per frame (waking at
SCHED_FIFO 61 for each of the ~3 frames per period cost 15-17 % of a core and
preempted the loops).  It counts the SYNCs another node sent: a second
producer on the bus makes every synchronous board step twice per period,
which the run reports.

After a late wake-up it catches up, as the device's own 1 ms clock does: the
SYNCs due are sent one after the other, each once the cycle of the one before
is answered (the master's command, an RPDO1, seen on the bus) or a period
after it, so the board takes each as a cycle with its command: sent at once,
they made the board step its model once per SYNC on one held command (55 ms
of a host stall: the gyroscope's RMS 50x its lockstep run's, for a second).  On this rig a late wake-up is mostly the host
stalling every process at once (a VM's vCPU not running: the producer at
SCHED_FIFO 61 was 24 and 96 ms late in a benchmark), and the board's
watchdog counts the ticks of its own clock, which catches up; a producer
that skipped the periods instead (``catch_up=False``, as a hardware timer
would: one SYNC, then the next deadline ahead) left the board too few SYNC
cycles, and commands, for the ticks its clock counted, and it tripped
(docs/benchmarks.md).  The SYNCs sent a whole period late or more are
counted (``late_syncs``), and the periods skipped without catch-up.
"""

from __future__ import annotations

import time
from typing import Callable

import can

from rig.errors import BusError
from rig.realtime.clock import TickClock
from rig.realtime.loops import StopFlag, await_answer
from rig.states import SYNC_COB_ID, TICK_NS


def sync_frame() -> can.Message:
    """One SYNC: COB-ID 0x080, 0 bytes (no 0x1019 counter)."""
    return can.Message(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=False)


def _is_rpdo(msg: can.Message) -> bool:
    """RPDO1 of a node (0x201..0x27F, CiA 301's predefined set): the master's command."""
    return 0x201 <= msg.arbitration_id <= 0x27F and not msg.is_extended_id and not msg.is_error_frame


def _is_sync(msg: can.Message) -> bool:
    return msg.arbitration_id == SYNC_COB_ID and not msg.is_extended_id and not msg.is_error_frame


def sync_loop(bus: can.BusABC, *, duration_s: float | None, stop: StopFlag,
              clock: TickClock | None = None, catch_up: bool = True,
              sleep: Callable[[float], None] = time.sleep) -> dict:
    """Send SYNC every period until ``duration_s`` or a stop; return the report (JSON-able).

    ``catch_up=False``: after a late wake-up one SYNC, then the next deadline ahead.
    ``sleep`` (and the clock's time) can be a test's.
    """
    clock = clock or TickClock(TICK_NS)
    max_syncs = None if duration_s is None else int(round(duration_s * 1e9 / clock.period_ns))
    sent = missed = foreign = 0
    frame = sync_frame()

    def answered(msg: can.Message) -> bool:
        """The master's command (an RPDO1) closes the cycle; another producer's SYNC is counted."""
        nonlocal foreign
        if _is_rpdo(msg):
            return True
        foreign += _is_sync(msg)
        return False
    clock.start()
    while not stop.set:
        wait = clock.remaining_s()
        if wait > 0:
            sleep(wait)
            continue  # a signal may have cut the sleep short
        clock.begin_tick()
        try:
            bus.send(frame)
        except can.CanError as exc:
            raise BusError(f"sending SYNC failed: {exc}") from exc
        sent += 1
        while (msg := bus.recv(timeout=0)) is not None:
            foreign += _is_sync(msg)  # not ours: a node does not receive its own frames
        clock.end_tick()
        if not catch_up:
            missed += clock.skip_missed()
        elif clock.remaining_s() <= 0:  # catching up: the next SYNC only once this cycle is answered
            await_answer(bus, clock, answered)
        if max_syncs is not None and sent >= max_syncs:
            break
    return {"role": "sync", "stopped_by": stop.reason or "duration", "syncs_sent": sent,
            "catch_up": catch_up, "late_syncs": clock.overruns, "missed_periods": missed,
            "foreign_syncs": foreign, "period_us": clock.period_ns / 1000,
            "timing": clock.stats().as_dict()}
