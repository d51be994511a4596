"""The default mode's goals in ``bench/bench_rig.py``: they hold at their bounds and fail past them.

One board in bitrate timing: misses at most 1.25x the floor's, round trip p99 at most the
floor's plus both frames' wire time plus 100 us, the rig's CPU at most 35 % of a core; three
boards: each board's median ratio over the rounds at most 2x the round's floor.
"""

from __future__ import annotations

import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench"
sys.path.insert(0, str(BENCH))
import bench_rig  # noqa: E402

FLOOR = {"misses_1e5": 400.0, "rtt_p99": 300.0}
CPU = {"cpu device": 12.0, "cpu controller": 12.0, "cpu recorder": 8.0, "cpu bus server": 3.0,
       "cpu conductor": 9.0}  # the conductor is not the rig's: 35.0 % without it


def _rig(misses: float, rtt: float, **cpu: float) -> dict[str, float]:
    return {"misses_1e5": misses, "rtt_p99": rtt, **CPU, **{f"cpu {k}": v for k, v in cpu.items()}}


def test_one_board_at_its_bounds_meets_every_goal_and_fails_past_each() -> None:
    sensor, command = bench_rig.wire_us("hydraulic")
    rtt = FLOOR["rtt_p99"] + sensor + command + 100.0
    assert all(bench_rig.bitrate_goals("rig hydraulic", _rig(500.0, rtt), FLOOR).values())
    for worse in (_rig(500.1, rtt), _rig(500.0, rtt + 0.1), _rig(500.0, rtt, device=12.1)):
        goals = bench_rig.bitrate_goals("rig hydraulic", worse, FLOOR)
        assert list(goals.values()).count(False) == 1  # must fail: just past one bound


def test_three_boards_fail_on_the_median_round_only() -> None:
    floor = [{"misses_1e5": 100.0}] * 3
    rows = [{f"misses_1e5 {d}": v for d in bench_rig.DEVICES} for v in (500.0, 200.0, 150.0)]
    assert all(bench_rig.three_goals(rows, floor).values())  # one bad round of three
    rows[2] = {f"misses_1e5 {d}": 201.0 for d in bench_rig.DEVICES}
    assert not any(bench_rig.three_goals(rows, floor).values())  # must fail: median 2.01x


def test_three_boards_on_a_floor_of_no_miss_pass_only_without_a_miss() -> None:
    floor = [{"misses_1e5": 0.0}] * 3
    none = {f"misses_1e5 {d}": 0.0 for d in bench_rig.DEVICES}
    one = {f"misses_1e5 {d}": 7.0 for d in bench_rig.DEVICES}
    assert all(bench_rig.three_goals([none, none, one], floor).values())  # 0 on 0: not worse
    assert not any(bench_rig.three_goals([none, one, one], floor).values())  # must fail: a miss on 0
