"""SIGSTOP of the controller for 200 ms or more in a real-time ``rig run``, then SIGCONT.

The device must go fail-safe on its watchdog; the controller, when it runs again,
must answer only the newest sensor frame (latest-value semantics: no command for a
sample older than one 1 ms period), say that it skipped the rest, and the run must
fail naming the trip.
"""

from __future__ import annotations

import json
import os
import signal
import time

import pytest

from rig.protocol import load_protocol
from rig.recording.reader import Truncation, iter_recorded, read_messages
from rig.recording.topics import EVENTS_TOPIC
from rig.states import FaultCode
from robust_helpers import RigThread, on_bus_clock, settings

pytestmark = pytest.mark.realtime

STALL_S = 0.2
# ...and until the board has sent this many samples the stopped controller could not answer: a
# host stall over the window holds the board up too, and a board that did not tick then saw no
# stalled controller (its catch-up is paced by the answers, rig/realtime/loops.py): the fault is
# made, not assumed
STALL_SAMPLES = 150
WATCHDOG_MS = 20
# the EMCY follows the last command by the watchdog on the board's own clock (its ticks, exactly);
# on the bus's clock the board's own delays add to it: a SCHED_FIFO board (root) is late by at
# most a tick or so, and 10 ms covers a tick that a loaded 2-core host delays (still half the
# watchdog); a SCHED_OTHER board (another user) waits its turn among the suite's busy workers,
# one of the fair scheduler's periods or more (a run as uid 1000 tripped 31.4 ms after the last
# command, its count of ticks still 20): 100 ms, four such periods
EMCY_MARGIN_MS = {True: 10.0, False: 100.0}


def test_stalled_controller_answers_only_fresh_samples_and_the_run_fails(tmp_path):
    # 10 s: the stall comes at ~0.3 s of the run, and a loaded machine may take seconds to see it
    # start; the controller must still be running when the test stops it
    run = RigThread(settings(tmp_path, 10.0)).start()
    try:
        run.wait_commands(300)
        controller = run.child("controller")
        os.kill(controller.pid, signal.SIGSTOP)
        t_stop = (time.time(), time.monotonic())
        time.sleep(STALL_S)  # the fault itself: the controller is stopped this long
        run.wait_frames(load_protocol("hydraulic").sensors.frame_id, STALL_SAMPLES, after=t_stop)
        os.kill(controller.pid, signal.SIGCONT)
        t_cont = (time.time(), time.monotonic())
    finally:
        outcome = run.join()
    device = outcome.reports.get("device", {})
    assert not outcome.ok, (outcome.problems, device.get("counters"), device.get("events"),
                            t_stop, t_cont)
    assert any("watchdog tripped" in p for p in outcome.problems), outcome.problems
    assert any("fail-safe" in p for p in outcome.problems), outcome.problems

    ctl = outcome.reports["controller"]
    # the device kept sending at 1 kHz while the controller slept: ~200 frames queued,
    # all but the newest skipped (100: half, for a device itself delayed by the host)
    assert ctl["counters"]["sensor_skipped"] >= 100, ctl["counters"]
    assert ctl["answered_age_max_us"] <= ctl["max_age_us"] == 1000.0

    proto = load_protocol("hydraulic")
    frames = list(read_messages(outcome.settings.path, truncation=Truncation.STOP))
    stop_t, cont_t = (on_bus_clock(frames[0].timestamp, t) for t in (t_stop, t_cont))
    commands = [m.timestamp for m in frames if m.arbitration_id == proto.command.frame_id]
    sensors = [m.timestamp for m in frames if m.arbitration_id == proto.sensors.frame_id]
    emcy = [(m.timestamp, d) for m in frames if m.arbitration_id == proto.emcy.frame_id
            and int((d := proto.emcy.decode(bytes(m.data)))["FaultCode"]) == FaultCode.WATCHDOG]
    before = [t for t in commands if t <= stop_t + 0.01]
    assert emcy and before
    assert emcy[0][1]["FaultValue"] == WATCHDOG_MS  # the board's ticks without a command when it tripped
    trip_ms = (emcy[0][0] - before[-1]) * 1e3
    fifo = str(device.get("realtime", "")).startswith("SCHED_FIFO")
    assert WATCHDOG_MS - 1 <= trip_ms <= WATCHDOG_MS + EMCY_MARGIN_MS[fifo], (trip_ms, device.get("realtime"))

    # each command after SIGCONT answers a distinct sensor frame at most a period old when
    # taken: never more commands than sensor frames sent since a little before SIGCONT
    window = 0.05
    after = [t for t in commands if cont_t < t <= cont_t + window]
    fresh = [t for t in sensors if cont_t - 0.005 < t <= cont_t + window]
    assert len(after) <= len(fresh) + 1, (len(after), len(fresh))

    skips = [json.loads(r.decode().detail_json) for r in iter_recorded(
        outcome.settings.path, topics=(EVENTS_TOPIC,), truncation=Truncation.STOP)
        if r.decode().kind == "skip"]
    assert skips and skips[0]["skipped"] == ctl["counters"]["sensor_skipped"]
