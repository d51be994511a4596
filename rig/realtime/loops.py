"""Real-time loops: the device on its 1 kHz clock, the controller on its frames.

Neither spins: the controller blocks in ``bus.recv(timeout)`` when idle (in
the SYNC cycle until its next SYNC); the device sleeps to its next deadline on
its own clock, and blocks in ``bus.recv`` until it in the SYNC cycle.  Each returns a report (a JSON-able dict) that
``rig run`` gathers into its summary and the recording's events.
"""

from __future__ import annotations

import signal
import time
from dataclasses import asdict
from typing import Callable

import can

from rig.nodes.device import DeviceFirmware
from rig.realtime.clock import TickClock
from rig.states import TICK_NS, TICK_S
from rig.metrics import StatsRing, percentiles_us
from rig.nodes.controller import ControllerNode
from rig.states import SYNC_COB_ID, NmtState
from rig.errors import BusError
from rig.metrics import RunningIndices
from rig.realtime import interrupts
from rig.realtime.timeouts import scaled


class StopFlag:
    """Set by SIGINT/SIGTERM (or by the caller); checked once per loop turn."""

    def __init__(self) -> None:
        self.set = False
        self.reason = ""

    def __call__(self, signum: int, _frame: object) -> None:
        self.set = True
        self.reason = signal.Signals(signum).name

    def install(self) -> "StopFlag":
        signal.signal(signal.SIGINT, self)
        signal.signal(signal.SIGTERM, self)
        if interrupts.taken:  # a Ctrl-C before this whose KeyboardInterrupt was dropped
            self.set, self.reason = True, interrupts.names()[0]
        return self


def _send(bus: can.BusABC, msg: can.Message) -> None:
    try:
        bus.send(msg)
    except can.CanError as exc:
        raise BusError(f"sending 0x{msg.arbitration_id:03X} failed: {exc}") from exc


class SyncWatch:
    """The SYNCs as the board saw them: interval deviations from 1 ms and the cycle's work."""

    def __init__(self) -> None:
        self.deviation = StatsRing()  # |interval - 1 ms|, ns
        self.work = StatsRing()
        self.gaps = 0                 # intervals of 1.5 ms or more (a SYNC late or missing)
        self._last: int | None = None

    def seen(self, t_ns: int, work_ns: int) -> None:
        if self._last is not None:
            interval = t_ns - self._last
            self.deviation.add(abs(interval - TICK_NS))
            self.gaps += interval >= 1.5 * TICK_NS
        self._last = t_ns
        self.work.add(work_ns)

    def report(self) -> dict:
        d50, d99, dmax = percentiles_us(self.deviation.values_us(), (50, 99, 100))
        w50, w99 = percentiles_us(self.work.values_us(), (50, 99))
        return {"syncs": len(self.work), "deviation_p50_us": d50, "deviation_p99_us": d99,
                "deviation_max_us": dmax, "gaps": self.gaps, "work_p50_us": w50, "work_p99_us": w99}


def await_answer(bus: can.BusABC, clock: TickClock, answered: Callable[[can.Message], bool]) -> None:
    """Catching up behind the clock: take frames for up to a period until ``answered`` says one
    closed the cycle just started, so that the next cycle goes out only once the loop has had
    its turn (the device-clocked board and the SYNC producer pace their catch-up so)."""
    deadline = clock.now_ns() + clock.period_ns
    while (left := deadline - clock.now_ns()) > 0:
        msg = bus.recv(timeout=left / 1e9)
        if msg is None or answered(msg):
            return


def device_loop(bus: can.BusABC, fw: DeviceFirmware, *, duration_s: float | None,
                stop: StopFlag, on_event: Callable[[str], None] | None = None,
                clock: TickClock | None = None,
                sleep: Callable[[float], None] = time.sleep) -> dict:
    """Run the board's firmware at 1 kHz until ``duration_s`` or a stop.

    The 1 ms clock ticks the firmware.  In the SYNC cycle a received frame is
    taken at once and what it made (the SYNC's TPDO, an SDO reply) is sent at
    once; on the board's own clock the loop sleeps to the tick and takes what
    arrived meanwhile first (a command is applied at the next tick either way),
    so it wakes once per tick rather than once per frame as well; SDO requests
    it serves after the tick's frames are out, so a master's traffic does not
    delay the tick.  A tick a period or
    more behind its deadline is a catch-up tick (this process was held up): the SYNC
    cycle's watchdog does not count it (:meth:`DeviceFirmware.tick`).  On the own clock
    the catch-up is paced by the loop, as the SYNC producer's: each tick due once the
    command answering the sample before has come, or a period after that sample, never
    faster.  A host stall holds up the controller too; ticks run back to back would step
    the model on one held command, a deadline miss each, and trip the watchdog on a stall
    longer than its time, the controller never having had its turn.
    """
    clock = clock or TickClock(1_000_000)
    max_ticks = None if duration_s is None else int(round(duration_s * 1000))
    seen_events = 0
    syncs = SyncWatch()

    def take(msg: can.Message) -> None:
        if msg.arbitration_id == SYNC_COB_ID and not msg.is_extended_id:
            t_ns = time.perf_counter_ns()
            fw.on_message(msg)
            syncs.seen(t_ns, time.perf_counter_ns() - t_ns)
        else:
            fw.on_message(msg)
        for frame in fw.drain():
            _send(bus, frame)

    def answered(msg: can.Message) -> bool:
        take(msg)
        return not fw.awaiting_command
    clock.start()
    waited = True
    while not stop.set:
        wait = clock.remaining_s()
        if wait > 0 and fw.sync_mode:  # the SYNC drives the cycle: each frame is taken as it comes
            waited = True
            msg = bus.recv(timeout=wait)
            if msg is not None:
                take(msg)
            continue
        if wait > 0:  # the own clock: what arrives waits for the tick, one wake-up per tick
            sleep(wait)
            waited = False
        background: list[can.Message] = []
        if not waited:  # frames that arrived meanwhile (asleep, or behind schedule)
            while (msg := bus.recv(timeout=0)) is not None:
                if fw.is_sdo_request(msg):  # served after the tick, as a board's background task
                    background.append(msg)
                else:
                    take(msg)
        waited = False
        clock.begin_tick()
        for frame in fw.tick(clock.overrun):  # an overrun is a catch-up tick
            _send(bus, frame)
        clock.end_tick()
        for msg in background:  # its reply goes out now, not with the next tick's frames
            take(msg)
        if clock.remaining_s() <= 0 and not fw.sync_mode and fw.awaiting_command:
            await_answer(bus, clock, answered)  # catching up: paced by the loop
        if on_event is not None and len(fw.events) > seen_events:
            for _tick, text in fw.events[seen_events:]:
                on_event(text)
            seen_events = len(fw.events)
        if max_ticks is not None and clock.k >= max_ticks:
            break
    return {"role": "device", "device": fw.device.name, "node_id": fw.node_id,
            "stopped_by": stop.reason or "duration", "timing": clock.stats().as_dict(),
            "cycle": "sync" if fw.sync_mode else "device", "sync": syncs.report(),
            "counters": asdict(fw.counters), "final_state": fw.status_values(),
            "events": [f"tick {k}: {text}" for k, text in fw.events[-200:]]}


EPOCH_STAMP_MIN = 1e9  # a bus timestamp above this is epoch seconds (python-can), else CLOCK_MONOTONIC


def bus_age_s(timestamp: float) -> float:
    """Seconds since a frame's bus timestamp: epoch seconds (python-can) or CLOCK_MONOTONIC."""
    return (time.time() if timestamp > EPOCH_STAMP_MIN else time.monotonic()) - timestamp


SKIPPED_KEEP = 5000  # skipped sensor frames whose timestamps the report lists (for replay)
# a board whose heartbeat says OPERATIONAL sends a sample every period (or every SYNC): none for
# this long after that is no slow start but a fault (a filter, a lost ID, no SYNC producer)
SILENT_OPERATIONAL_S = 2.0


def controller_loop(bus: can.BusABC, node: ControllerNode, *, duration_s: float | None,
                    stop: StopFlag, indices: RunningIndices | None = None,
                    on_event: Callable[[str], None] | None = None,
                    first_frame_timeout_s: float = 15.0, max_age_s: float = TICK_S,
                    produce_sync: bool = True, silent_operational_s: float = SILENT_OPERATIONAL_S) -> dict:
    """Answer the newest sensor frame with a command for ``duration_s`` (wall) or until a stop.

    Latest-value semantics, as a CAN controller's receive mailbox: on a sensor
    frame the queue is drained without waiting; only the newest sensor frame is
    answered, the others (and one older than ``max_age_s`` by its bus
    timestamp) are taken unanswered and counted as skipped.  Other frames
    (heartbeat, status, EMCY) all reach the node.

    The duration counts from the first sensor frame, so a device that starts
    later does not shorten the run; none within ``first_frame_timeout_s`` ends
    it, nor within ``silent_operational_s`` of the board's first heartbeat in
    OPERATIONAL (a board that is up and sends no sample).  Records the compute latency (frame received to command sent) and feeds
    the law's monitor values to ``indices``.  In the SYNC cycle with
    ``produce_sync`` it sends SYNC on a 1 kHz clock of its own, waiting for
    frames in between (behind its clock, each SYNC once the sample of the one
    before came, or a period after it: never a burst of cycles on one command);
    without, another node (``rig sync``) produces it and this
    loop only answers the sensor frames.  A failed SDO configuration (the node
    as master) ends the run.
    """
    first_frame_timeout_s = scaled(first_frame_timeout_s)
    silent_operational_s = scaled(silent_operational_s)
    t_operational: float | None = None  # since when the board's heartbeat says OPERATIONAL, no sample
    max_age_s = scaled(max_age_s)  # a slower machine takes longer from the kernel's stamp to here
    compute = StatsRing()
    skipped_at: list[float] = []  # bus timestamps of skipped sensor frames (the first SKIPPED_KEEP)
    answered_age_max = 0.0
    sync_clock = TickClock(1_000_000) if node.config.cycle == "sync" and produce_sync else None
    for frame in node.start():
        _send(bus, frame)
    if sync_clock is not None:
        sync_clock.start()
    sync_sent_ns, cycle_done = 0, True  # the last SYNC sent; whether its cycle's sample came
    t_open = time.perf_counter()
    t_start: float | None = None
    seen_events = 0
    sensors_id = node.proto.sensors.frame_id

    def take(msg: can.Message) -> None:
        for reply in node.on_message(msg, now=time.perf_counter()):
            _send(bus, reply)

    def skip(msg: can.Message) -> None:
        node.on_message(msg, now=time.perf_counter(), answer=False)
        if len(skipped_at) < SKIPPED_KEEP:
            skipped_at.append(msg.timestamp)

    while not stop.set:
        now = time.perf_counter()
        if t_start is None:
            if now - t_open >= first_frame_timeout_s:
                stop.reason = f"no sensor frame within {first_frame_timeout_s:g} s"
                break
            if node.device_nmt != NmtState.OPERATIONAL or node.counters.sensor_ok:
                t_operational = None  # not up (again), or samples came (skipped as stale: not silent)
            elif t_operational is None:
                t_operational = now
            elif now - t_operational >= silent_operational_s:
                stop.reason = (f"no sensor frame within {silent_operational_s:g} s of the board's "
                               f"heartbeat in OPERATIONAL"
                               + (" (in the SYNC cycle: is a SYNC producer running?)"
                                  if node.config.cycle == "sync" and sync_clock is None else ""))
                break
        elif duration_s is not None and now - t_start >= duration_s:
            break
        if node.config_error:
            stop.reason = node.config_error
            break
        timeout = 0.05
        if sync_clock is not None:
            timeout = sync_clock.remaining_s()
            waited_ns = sync_clock.now_ns() - sync_sent_ns
            if timeout <= 0 and (cycle_done or waited_ns >= sync_clock.period_ns):
                sync_clock.begin_tick()
                _send(bus, node.sync())
                sync_clock.end_tick()
                sync_sent_ns, cycle_done = sync_clock.now_ns(), False
                continue
            if timeout <= 0:  # catching up: this cycle's sample first (at most a period), as lockstep
                timeout = (sync_clock.period_ns - waited_ns) / 1e9
            timeout = min(timeout, 0.05)
        msg = bus.recv(timeout=timeout)
        if msg is not None and msg.arbitration_id != sensors_id:
            take(msg)
        elif msg is not None:
            cycle_done = True
            while (nxt := bus.recv(timeout=0)) is not None:  # the mailbox: keep the newest sample
                if nxt.arbitration_id == sensors_id:
                    skip(msg)
                    msg = nxt
                else:
                    take(nxt)
            t_rx = time.perf_counter_ns()
            age = bus_age_s(msg.timestamp)
            if age > max_age_s:
                skip(msg)  # never command for a sample older than one period
            else:
                k_before = node.k
                replies = node.on_message(msg, now=t_rx / 1e9)
                for reply in replies:
                    _send(bus, reply)
                if replies:
                    if t_start is None:
                        t_start = t_rx / 1e9
                    compute.add(time.perf_counter_ns() - t_rx)
                    answered_age_max = max(answered_age_max, age)
                    if indices is not None and node.k != k_before:
                        indices.add(node.k, node.controller.monitor(), node.last_command or {})
        for frame in node.poll(time.perf_counter()):
            _send(bus, frame)
        if on_event is not None and len(node.events) > seen_events:
            for _t, text in node.events[seen_events:]:
                on_event(text)
            seen_events = len(node.events)
    for frame in node.stop():
        try:
            _send(bus, frame)
        except BusError:
            break  # the bus went away first: the device's watchdog takes over
    c50, c99, cmax = percentiles_us(compute.values_us(), (50, 99, 100))
    counters = asdict(node.counters)
    counters["emcy"] = counters["emcy"][-50:]
    return {"role": "controller", "device": node.device_name, "stopped_by": stop.reason or "duration",
            "compute_us": {"p50": c50, "p99": c99, "max": cmax, "n": len(compute)},
            "answered_age_max_us": answered_age_max * 1e6, "max_age_us": max_age_s * 1e6,
            "skipped_timestamps": skipped_at, "cycle": node.config.cycle,
            "sync_producer": sync_clock is not None,
            "sync_timing": sync_clock.stats().as_dict() if sync_clock is not None else None,
            "sdo_readback": node.readback, "config_error": node.config_error,
            "counters": counters, "events": [text for _t, text in node.events[-200:]]}
