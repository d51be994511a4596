"""The run's frame verdict: fewer recorded than on the bus is a loss; more is a late outside sender."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

from rig.realtime.conductor import Rig, RigSettings, RunOutcome
from rig.realtime.summary import summary_rows


def _outcome(on_bus: int, recorded: int) -> RunOutcome:
    settings = RigSettings(device="hydraulic", law="bc-td", scenario="test2", duration_s=1.0, seed=0,
                           watchdog_ms=20, path=Path("x.mcap"), bus_flags=())
    return RunOutcome(settings, reports={"recorder": {"frames_written": recorded}},
                      bus_stats={"frames": on_bus})


def _judged(o: RunOutcome) -> list[str]:
    judge = SimpleNamespace(_flag_problem=lambda outcome, text: outcome.problems.append(text))
    Rig._judge_recording(judge, o)
    return o.problems


def _frames_row(o: RunOutcome) -> str:
    return dict(summary_rows(o))["frames"]


@pytest.mark.parametrize("on_bus,recorded,problem,verdict", [
    (100, 100, None, "(all recorded)"),
    (100, 97, "3 frame(s) on the bus NOT recorded", "(3 NOT recorded)"),
    # a CANopen master outside the run sent once more after the bus's counters were read
    (100, 101, None, "(all recorded, and 1 sent after the bus's count)"),
])
def test_frames_verdict(on_bus: int, recorded: int, problem: str | None, verdict: str) -> None:
    o = _outcome(on_bus, recorded)
    assert _judged(o) == ([problem] if problem else [])
    assert _frames_row(o).endswith(verdict)


@pytest.mark.parametrize("drops,problem", [
    (0, None), (None, None),
    (7, "the recorder's socket dropped 7 frame(s): NOT recorded"),
])
def test_the_recorders_kernel_drops_fail_the_run(drops, problem) -> None:
    # SocketCAN: the bus's own count is not the rig's; the recorder's socket says what it lost
    o = RunOutcome(_outcome(0, 0).settings, reports={"recorder": {"frames_written": 50, "kernel_drops": drops}},
                   bus_stats=None)
    assert _judged(o) == ([problem] if problem else [])
