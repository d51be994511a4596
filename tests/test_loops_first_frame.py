"""The controller loop's wait for a first sample: a board heard up and silent ends the run soon.

A python-can ``virtual`` bus in this process stands for the board: it sends heartbeats and no
sample; the loop's own clock is the wall clock, with short limits.
"""

from __future__ import annotations

import threading
import time

import can
import pytest

from rig import registry
from rig.nodes.controller import ControllerConfig, ControllerNode
from rig.protocol import load_protocol
from rig.realtime.loops import StopFlag, controller_loop
from rig.states import NmtState


def _run(state: NmtState, cycle: str = "device", **limits: float) -> tuple[dict, float]:
    law, scenario = registry.resolve("hydraulic", None, None)
    node = ControllerNode("hydraulic", registry.make_controller("hydraulic", law, scenario),
                          ControllerConfig(node_id=1, cycle=cycle))
    proto = load_protocol("hydraulic")
    channel = f"first-frame-{time.monotonic_ns()}"
    ours = can.Bus(interface="virtual", channel=channel)
    board = can.Bus(interface="virtual", channel=channel)
    beat = can.Message(arbitration_id=proto.heartbeat.frame_id, is_extended_id=False,
                       data=proto.heartbeat.encode({"NmtState": int(state)}))
    done = threading.Event()

    def beats() -> None:  # a board up at the heartbeat's period, and silent otherwise
        while not done.wait(0.05):
            board.send(beat)
    t = threading.Thread(target=beats)
    t.start()
    t0 = time.monotonic()
    try:
        report = controller_loop(ours, node, duration_s=1.0, stop=StopFlag(), produce_sync=False,
                                 **limits)
    finally:
        done.set()
        t.join()
        ours.shutdown()
        board.shutdown()
    return report, time.monotonic() - t0


def test_an_operational_board_without_samples_ends_the_wait_soon():
    report, took = _run(NmtState.OPERATIONAL, first_frame_timeout_s=30.0, silent_operational_s=0.3)
    assert report["stopped_by"] == "no sensor frame within 0.3 s of the board's heartbeat in OPERATIONAL"
    assert report["counters"]["heartbeats"] > 0 and took < 30.0


def test_in_the_sync_cycle_without_a_producer_the_reason_names_it():
    report, _ = _run(NmtState.OPERATIONAL, cycle="sync", first_frame_timeout_s=30.0,
                     silent_operational_s=0.3)
    assert report["stopped_by"].endswith("(in the SYNC cycle: is a SYNC producer running?)")


@pytest.mark.parametrize("state", [NmtState.PRE_OPERATIONAL, NmtState.STOPPED], ids=lambda s: s.name)
def test_a_board_not_operational_gets_the_whole_first_frame_wait(state):
    """Must come out the other way: not yet started (or stopped) is no silent board."""
    report, took = _run(state, first_frame_timeout_s=0.8, silent_operational_s=0.1)
    assert report["stopped_by"] == "no sensor frame within 0.8 s"
    assert took >= 0.8
