"""The example's own suite, on hilrig's pytest plugin (fixture emulated_device, assert_* helpers)."""

from __future__ import annotations

import can
import pytest

from hilrig_example.law import PositionP
from rig.pytest_plugin import assert_deadline_misses, assert_no_e2e_errors, assert_no_fail_safe, assert_tracking


def test_motor_pi_tracks_the_sine(emulated_device):
    board = emulated_device("motor", scenario="sine")
    result = board.run(seconds=2)
    assert_tracking(result, IAPE=2.0, RMS=1.0)  # rad/s, against 30 rad/s of amplitude
    assert_no_fail_safe(result)
    assert_no_e2e_errors(result)
    assert_deadline_misses(result, at_most=0)  # lockstep: every command arrives within its tick
    assert board.recording.exists()


def test_position_law_on_the_servo_valve(emulated_device):
    board = emulated_device("hydraulic", scenario="test1")
    result = board.run(controller=PositionP(scenario=None), seconds=1)
    assert_no_fail_safe(result)
    assert result.indices["IAPE"] < 0.02  # m: a P law holds 55 mm within 2 cm of a 1 cm sine


def test_position_law_by_entry_point_name(emulated_device):
    result = emulated_device("hydraulic").run(controller="position-p", seconds=1)
    assert result.law == "position-p"
    assert_no_e2e_errors(result)


@pytest.mark.realtime
def test_motor_board_on_a_bus(emulated_device):
    board = emulated_device("motor", realtime=True)
    with can.Bus(**board.bus_kwargs) as bus:
        msg = bus.recv(5.0)  # the board's status and heartbeat, while it waits for NMT start
    assert msg is not None
