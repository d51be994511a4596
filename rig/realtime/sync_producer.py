"""The SYNC producer: a node of its own that sends SYNC (0x080) on the 1 kHz clock, nothing else.

On a CANopen network the SYNC producer is one node with its own timer; the
boards' synchronous PDOs follow it whatever the master's application does.
So a stall of the controller process (a page fault, a preempted interpreter)
holds back its commands, which the board's watchdog covers, but not the
cycle: the board goes on sampling and sending its TPDO on every SYNC.

The loop blocks in ``bus.recv`` until each deadline (every frame reaches every
member of the bus, so it reads and drops them rather than let its queue fill)
and counts the SYNCs another node sent: a second producer on the bus makes
every synchronous board step twice per period, which the run reports.

A late wake-up sends one SYNC and moves on to the next deadline ahead: a
burst of SYNCs to catch up would step the board's model several times with
no command in between, which a real producer's timer never does.  The
periods missed so are counted.
"""

from __future__ import annotations

import can

from rig.errors import BusError
from rig.realtime.clock import TickClock
from rig.realtime.loops import StopFlag
from rig.states import SYNC_COB_ID, TICK_NS


def sync_frame() -> can.Message:
    """One SYNC: COB-ID 0x080, 0 bytes (no 0x1019 counter)."""
    return can.Message(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=False)


def sync_loop(bus: can.BusABC, *, duration_s: float | None, stop: StopFlag,
              clock: TickClock | None = None) -> dict:
    """Send SYNC every period until ``duration_s`` or a stop; return the report (JSON-able)."""
    clock = clock or TickClock(TICK_NS)
    max_syncs = None if duration_s is None else int(round(duration_s * 1e9 / clock.period_ns))
    sent = missed = foreign = 0
    frame = sync_frame()
    clock.start()
    while not stop.set:
        wait = clock.remaining_s()
        if wait > 0:
            msg = bus.recv(timeout=wait)
            if msg is not None and msg.arbitration_id == SYNC_COB_ID and not msg.is_extended_id \
                    and not msg.is_error_frame:
                foreign += 1  # not ours: a node does not receive its own frames
            continue
        clock.begin_tick()
        try:
            bus.send(frame)
        except can.CanError as exc:
            raise BusError(f"sending SYNC failed: {exc}") from exc
        sent += 1
        clock.end_tick()
        missed += clock.skip_missed()
        if max_syncs is not None and sent >= max_syncs:
            break
    return {"role": "sync", "stopped_by": stop.reason or "duration", "syncs_sent": sent,
            "missed_periods": missed, "foreign_syncs": foreign, "period_us": clock.period_ns / 1000,
            "timing": clock.stats().as_dict()}
