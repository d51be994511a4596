"""The lockstep speed table of ``bench/bench_campaign.py``: its goal can fail, and its baseline runs.

Each round times every device with the C extensions and, in a child where none of them
imports, with their Python twins: the table's verdict is the goal's (50x real time, 20 us of
CPU per 1 ms tick), and the Python-only row is a contestant measured in the same round.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import timeout_scale

BENCH = Path(__file__).resolve().parents[1] / "bench"
sys.path.insert(0, str(BENCH))
import bench_campaign  # noqa: E402
import lockstep_python_only  # noqa: E402


def test_the_goal_is_20_us_per_tick_and_can_fail() -> None:
    assert bench_campaign.goal(20.0) == "ok"
    assert bench_campaign.goal(20.01) == "MISS"  # must fail: just over the goal's time


def test_every_extension_the_project_builds_is_left_out_of_the_baseline() -> None:
    names = lockstep_python_only.extension_modules()
    assert {"rig.protocol._codec", "firmware_sim.hydraulic._stepper", "controllers.gyro._law"} <= set(names)


@pytest.mark.slow
def test_the_table_prints_both_rows_with_their_verdicts() -> None:
    done = subprocess.run([sys.executable, str(BENCH / "bench_campaign.py"), "--lockstep-only",
                           "--rounds", "1", "--ticks", "300"], capture_output=True, text=True,
                          timeout=240 * timeout_scale())
    assert done.returncode == 0, done.stderr
    rows = re.findall(r"^(\w+)\s+Python only\s+([\d.]+) us/tick =\s+([\d.]+)x \(goal: (ok|MISS)\); "
                      r"with the C extensions x([\d.]+) faster", done.stdout, re.M)
    assert {r[0] for r in rows} == {"hydraulic", "gyro", "electrostatic"}, done.stdout
    for _dev, us, _x, verdict, _ratio in rows:
        assert verdict == bench_campaign.goal(float(us))  # the printed verdict is the figure's
    from firmware_sim.hydraulic import plant
    if plant._CStepper is not None:  # built here: the C path is the faster one for every device
        assert all(float(r[4]) > 1.0 for r in rows), done.stdout
