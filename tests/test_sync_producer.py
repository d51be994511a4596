"""The SYNC producer node (``rig sync``): a cycle that survives a controller stall.

The loop without a wall clock (a fake bus and a fake time: one SYNC per
period, the SYNCs due caught up after a late wake-up, or skipped with
``catch_up=False``, another producer's SYNCs counted); ``rig sync`` as a process beside a second producer; and ``rig run
--cycle sync`` with the controller stopped (SIGSTOP) for a stretch shorter
than the watchdog: with the producer node the SYNC and the board's TPDOs go
on and the board counts the cycles it held its command; with the controller
as the producer (``sync_producer="controller"``) the SYNC stops with it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import can
import pytest

from conftest import ROOT, bus_stats, rig_cli, wait_for
from rig.errors import ConfigError
from rig.realtime.clock import TickClock
from rig.realtime.conductor import Rig, RigSettings, RunOutcome
from rig.realtime.loops import StopFlag
from rig.realtime.summary import format_summary
from rig.sim.replay import read_frames
from rig.realtime.sync_producer import sync_loop
from rig.states import SYNC_COB_ID

PERIOD_NS = 1_000_000


class FakeTime:
    def __init__(self) -> None:
        self.ns = 0

    def __call__(self) -> int:
        return self.ns


class FakeBus:
    """A bus on fake time: ``sleep`` sleeps its time (plus a scripted stall), ``recv`` hands out
    the frames queued for it, ``send`` notes the time."""

    def __init__(self, now: FakeTime, incoming: list[can.Message], stall_at: int = -1,
                 stall_ns: int = 0) -> None:
        self.now, self.incoming = now, list(incoming)
        self.sent: list[tuple[int, can.Message]] = []
        self.stall_at, self.stall_ns = stall_at, stall_ns

    def sleep(self, seconds: float) -> None:
        self.now.ns += int(seconds * 1e9) + 1
        if len(self.sent) == self.stall_at:
            self.now.ns += self.stall_ns
            self.stall_at = -1

    def recv(self, timeout: float) -> can.Message | None:
        return self.incoming.pop(0) if self.incoming else None

    def send(self, msg: can.Message) -> None:
        self.sent.append((self.now.ns, msg))


def _loop(bus: FakeBus, now: FakeTime, syncs: int, catch_up: bool = True) -> dict:
    clock = TickClock(PERIOD_NS, now=now, wake_advance=False)
    return sync_loop(bus, duration_s=syncs * PERIOD_NS / 1e9, stop=StopFlag(), clock=clock,
                     catch_up=catch_up, sleep=bus.sleep)


def test_sync_loop_sends_one_sync_per_period_and_counts_another_producers() -> None:
    now = FakeTime()
    incoming = [can.Message(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=False),
                can.Message(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=True),  # not a SYNC
                can.Message(arbitration_id=SYNC_COB_ID + 1, data=bytes(8), is_extended_id=False),  # EMCY
                can.Message(arbitration_id=SYNC_COB_ID, data=b"\x05", is_extended_id=False)]
    bus = FakeBus(now, incoming)
    report = _loop(bus, now, 50)
    assert report["syncs_sent"] == 50 and len(bus.sent) == 50
    assert all(m.arbitration_id == SYNC_COB_ID and not m.is_extended_id and m.dlc == 0
               for _, m in bus.sent)
    times = [t for t, _ in bus.sent]
    assert all(b - a >= PERIOD_NS - 1 for a, b in zip(times, times[1:]))
    assert report["foreign_syncs"] == 2 and report["missed_periods"] == 0


STALL_NS = 5 * PERIOD_NS + PERIOD_NS // 2


def test_sync_loop_after_a_late_wake_up_catches_up() -> None:
    now = FakeTime()
    bus = FakeBus(now, [], stall_at=10, stall_ns=STALL_NS)
    report = _loop(bus, now, 30)
    times = [t for t, _ in bus.sent]
    # the SYNCs due are sent at once (as the board's own clock catches up its ticks), so the
    # number sent follows the time gone by: the 30 of 30 periods end within the 30th period
    assert sum(b == a for a, b in zip(times, times[1:])) == 5
    assert report["late_syncs"] >= 1 and report["missed_periods"] == 0 and report["catch_up"]
    assert times[-1] < 30 * PERIOD_NS + PERIOD_NS


def test_sync_loop_without_catch_up_sends_no_burst() -> None:
    now = FakeTime()
    bus = FakeBus(now, [], stall_at=10, stall_ns=STALL_NS)
    report = _loop(bus, now, 30, catch_up=False)
    times = [t for t, _ in bus.sent]
    gaps = [b - a for a, b in zip(times, times[1:])]
    # one SYNC at the late wake-up, then the next deadline ahead: never two within a period
    assert min(gaps) >= PERIOD_NS // 2 and max(gaps) > 5 * PERIOD_NS
    assert report["missed_periods"] == 5 and report["syncs_sent"] == 30


def test_tick_clock_skip_missed() -> None:
    now = FakeTime()
    clock = TickClock(PERIOD_NS, now=now, wake_advance=False)
    clock.start(t0_ns=0)
    assert clock.skip_missed() == 1 and clock.deadline_ns == PERIOD_NS  # deadline 0 is now
    now.ns = PERIOD_NS // 2
    assert clock.skip_missed() == 0
    now.ns = 4 * PERIOD_NS + 10
    assert clock.skip_missed() == 4 and clock.deadline_ns == 5 * PERIOD_NS


@pytest.mark.parametrize("argv, text", [
    (["run", "hydraulic", "--sync-producer", "node"], "--sync-producer needs --cycle sync"),
    (["control", "hydraulic", "--produce-sync"], "--produce-sync needs --cycle sync"),
    (["sync", "--priority", "0"], "--priority must be 1..99"),
    (["sync", "--fault", "nosuchkind"], "nosuchkind"),
])
def test_sync_flags_refused(argv: list[str], text: str, tmp_path: Path) -> None:
    proc = rig_cli(*argv, "--out", str(tmp_path)) if argv[0] == "run" else rig_cli(*argv)
    assert proc.returncode == 2 and text in proc.stderr, proc.stderr


def test_sync_run_setting_refused() -> None:
    with pytest.raises(ConfigError, match="sync_producer must be one of"):
        RigSettings(device="hydraulic", law="bc-td", scenario="test2", duration_s=1.0, seed=0,
                    watchdog_ms=20, path=Path("x.mcap"), bus_flags=(), cycle="sync",
                    sync_producer="plc")


@pytest.mark.realtime
def test_rig_sync_counts_the_syncs_of_another_producer(tmp_path: Path) -> None:
    from rig.bus import open_bus
    channel = f"syncprod-{os.getpid()}"
    report = tmp_path / "sync.json"
    with open_bus(interface="hilrig", channel=channel) as bus:
        proc = subprocess.Popen([sys.executable, "-m", "rig.cli.main", "sync", "--channel", channel,
                                 "--realtime", "off", "--report", str(report), "--quiet"], cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            seen = [0]

            def syncs(count: int) -> bool:
                # stops at the count: a producer sends for ever, so "until the queue is empty" never ends
                while seen[0] < count and (msg := bus.recv(timeout=0.05)) is not None:
                    seen[0] += msg.arbitration_id == SYNC_COB_ID
                return seen[0] >= count
            wait_for(lambda: syncs(1), "the producer's first SYNC", 60.0, watch=[proc])
            for _ in range(10):
                bus.send(can.Message(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=False))
            # 50 periods later it has read its queue through (it reads every period)
            mark = seen[0]
            wait_for(lambda: syncs(mark + 50), "50 more SYNCs", 60.0, watch=[proc])
        finally:
            proc.send_signal(signal.SIGINT)
            _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    r = json.loads(report.read_text())
    assert r["role"] == "sync" and r["stopped_by"] == "SIGINT"
    assert r["foreign_syncs"] == 10 and "another producer" in r["problem"]
    assert r["syncs_sent"] >= seen[0]


# -- rig run --cycle sync with the controller stopped ----------------------------------------------
STALL_S = 0.2       # "longer than a few ticks": 200 SYNC periods at 1 kHz
WATCHDOG_MS = 2000  # ... and well below the watchdog: the stall is the subject, not a trip
# A frame sent just before the stop is stamped at its end of frame, a few frame times later
# (a queue of contending frames at 1 Mbit/s is well under a millisecond).
STAMP_MARGIN_S = 0.002


def _stalled_run(tmp_path: Path, producer: str) -> tuple[RunOutcome, Counter, float]:
    """``rig run hydraulic --cycle sync`` with the controller SIGSTOPped for ``STALL_S`` once its loop runs.

    Returns the outcome, the frames per ID the recording holds from within the stall, and the
    stall's length.  Nothing asks the bus server anything while the controller is stopped: on a
    loaded machine its low-priority answers could take longer than the run has left, and the
    conductor ends a controller that outlives the run.
    """
    settings = RigSettings(device="hydraulic", law="bc-td", scenario="test2", duration_s=4.0, seed=0,
                           watchdog_ms=WATCHDOG_MS, path=tmp_path / f"stall-{producer}.mcap",
                           bus_flags=(), cycle="sync", sync_producer=producer)
    rig = Rig(settings)
    channel = rig.bus_flags[rig.bus_flags.index("--channel") + 1]
    box: dict[str, RunOutcome] = {}
    runner = threading.Thread(target=lambda: box.setdefault("outcome", rig.run()), daemon=True)
    runner.start()

    def sensor_frames() -> int:
        # the server answers at low priority: a loaded machine's may miss one call's 1 s timeout
        stats = wait_for(lambda: bus_stats(channel), f"the bus statistics of {channel!r}", 60.0)
        return stats["per_id"].get("0x181", 0)

    def controller():
        return next((c for c in rig.children if c.name == "controller" and c.proc is not None), None)
    ctl = wait_for(controller, "the controller process", 60.0)
    # the loop runs in the SYNC cycle: the board's TPDO1 (0x181) only comes once it is
    # configured by SDO and started
    wait_for(lambda: sensor_frames() >= 500, "500 sensor frames", 60.0, watch=[ctl])
    os.kill(ctl.pid, signal.SIGSTOP)
    stopped = time.time()  # epoch, as the recording's timestamps
    try:
        threading.Event().wait(STALL_S)  # the stall is this long by construction
    finally:
        resumed = time.time()
        os.kill(ctl.pid, signal.SIGCONT)
    runner.join(120)
    assert not runner.is_alive(), "rig run did not end"
    during = Counter(m.arbitration_id for m in read_frames(settings.path)
                     if stopped + STAMP_MARGIN_S < m.timestamp < resumed)
    return box["outcome"], during, resumed - stopped


@pytest.mark.realtime
def test_sync_goes_on_while_the_controller_is_stopped(tmp_path: Path) -> None:
    outcome, during, _ = _stalled_run(tmp_path, "node")
    assert outcome.ok, outcome.problems
    if not during:  # not one frame of any node within the stall: the whole bus stood still
        pytest.xfail("the controller was stopped inside a send, holding the bus file's lock: in "
                     "bitrate timing node to node every member then waits for it (a known defect, "
                     "docs/testing.md)")
    dev, producer = outcome.reports["device"], outcome.reports["sync"]
    # a stopped process sends nothing, and the cycle went on without it: the producer and the
    # board are SCHED_FIFO loops, so a tenth of the stall's periods is a bound that a host stall of
    # tens of ms (seen on this machine) still leaves far above
    assert during[0x201] == 0 and during[0x080] >= STALL_S * 1000 / 10, during
    assert during[0x181] >= during[0x080] - 2, during  # a TPDO per SYNC, the stall's edges aside
    # a SYNC cycle with no command holds the last one, counted as a deadline miss (the first SYNC
    # of the stall may still apply the last command sent before it)
    assert dev["cycle"] == "sync" and dev["counters"]["deadline_misses"] >= during[0x080] - 1
    assert dev["counters"]["watchdog_trips"] == 0 and not dev["final_state"]["FailSafe"]
    assert producer["syncs_sent"] >= dev["sync"]["syncs"] > 0 and producer["foreign_syncs"] == 0
    assert outcome.reports["controller"]["sync_producer"] is False
    assert outcome.reports["controller"]["counters"]["syncs_sent"] == 0
    text = format_summary(outcome)
    assert "SYNC producer" in text and "rig sync: sent" in text


@pytest.mark.realtime
def test_sync_stops_with_a_stopped_controller_that_produces_it(tmp_path: Path) -> None:
    outcome, during, stall = _stalled_run(tmp_path, "controller")
    assert outcome.ok, outcome.problems  # the stall is below the watchdog
    dev = outcome.reports["device"]
    assert "sync" not in outcome.reports and outcome.reports["controller"]["sync_producer"] is True
    # no SYNC from a stopped producer: the board saw one interval as long as the stall (half of
    # it: the board's own clock reads each SYNC as late as the machine lets it run)
    assert during[0x080] == 0, during
    assert dev["sync"]["deviation_max_us"] >= stall * 1e6 / 2
    assert "the controller: sent" in format_summary(outcome)
