"""The papers' results through the rig's own frames (lockstep): the shape each paper claims.

Each device's ``checks`` tests a paper claim so that it can fail (tests/test_claims_*.py
feed each a counter-example); ``FINDINGS`` says which claims this model reproduces and
which it does not (the paper's gains lose to PI on the servo valve, tuned alike BC-TD wins tests 1-2 only,
its advantage grows with seal friction and not with noise; the barrier contrast holds in a small region
only; the gyroscope's paper observer learns nothing, a learning one does, the random disturbance is no
worse and the drive is not smooth).
"""

from __future__ import annotations

import pytest

from rig.cli.main import main
from rig.reproduce import module, run_cases

# the hydraulic reproduction adds 44 condition-sweep runs, the gyro 13 runs of 30 tau (two minutes)
DEVICES = (pytest.param("hydraulic", marks=pytest.mark.slow), pytest.param("gyro", marks=pytest.mark.slow),
           "electrostatic")


@pytest.fixture(scope="module", params=DEVICES)
def reproduced(request):
    mod = module(request.param)
    return request.param, mod, run_cases(request.param, mod.CASES)


def test_every_claim_comes_out_as_documented(reproduced):
    device, mod, results = reproduced
    differ = [claim for claim, ok in mod.checks(results).items() if ok != mod.FINDINGS[claim]]
    assert not differ, f"{device}: {differ}\n{mod.table(results)}"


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


@pytest.mark.slow
def test_cli_prints_the_table_and_checks(tmp_path, capsys):
    assert main(["reproduce", "hydraulic", "--out", str(tmp_path), "--no-plots"]) == 0
    out = capsys.readouterr().out
    assert "Table 4" in out and "[does not hold] tuned alike: BC-TD beats PI with a 50 N load" in out
    assert "differs from the documented finding" not in out
