"""The papers' results through the rig's own frames (lockstep): the shape each paper claims.

Thresholds are the papers' claims as PLANTS.md and issue 5 state them (see each
device's ``checks``): BC-TD beats PI (tests 1-2, by more in 2), ties on the
square wave within 30 %, BC degrades under noise; the gyroscope tracks within
2 % of amplitude with a bounded observer error; the electrostatic plate never
touches, errors decay, and the quadratic law fails where the barrier holds.
"""

from __future__ import annotations

import pytest

from rig.cli.main import main
from rig.reproduce import module, run_cases

DEVICES = ("hydraulic", "gyro", "electrostatic")


@pytest.fixture(scope="module", params=DEVICES)
def reproduced(request):
    mod = module(request.param)
    return request.param, mod, run_cases(request.param, mod.CASES)


def test_every_claim_of_the_paper_holds(reproduced):
    device, mod, results = reproduced
    failed = [claim for claim, ok in mod.checks(results).items() if not ok]
    assert not failed, f"{device}: {failed}\n{mod.table(results)}"


def test_runs_went_through_the_frames(reproduced):
    _, _, results = reproduced
    for r in results.values():
        c = r.run.node.counters
        assert c.sensor_ok == len(r.run.k) > 0
        assert c.sensor_crc_errors == 0 and c.sensor_lost == 0
        if not r.run.firmware.fail_safe:  # a latched contact refuses commands, as it should
            assert r.run.firmware.counters.commands_ok >= c.sensor_ok - 1


def test_plots_are_written(reproduced, tmp_path):
    _, mod, results = reproduced
    for path in mod.plots(results, tmp_path):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


def test_cli_prints_the_table_and_checks(tmp_path, capsys):
    assert main(["reproduce", "hydraulic", "--out", str(tmp_path), "--no-plots"]) == 0
    out = capsys.readouterr().out
    assert "Table 4" in out and "[ok] by more in test 2" in out and "FAILED" not in out
