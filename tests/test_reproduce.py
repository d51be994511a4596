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
from rig.sim.reproduce import _cell, module, run_cases

# the hydraulic reproduction adds 44 condition-sweep runs, the gyro 13 runs of 30 tau (two minutes)
DEVICES = (pytest.param("hydraulic", marks=pytest.mark.slow), pytest.param("gyro", marks=pytest.mark.slow),
           "electrostatic")


@pytest.fixture(scope="module")
def _made() -> dict:
    """The runs made so far in this module, by device: the indirect parametrization below meets
    a device's fixture twice (pytest orders by parameter), and its runs are made once."""
    made: dict = {}
    yield made
    made.clear()


@pytest.fixture(scope="module", params=DEVICES)
def reproduced(request, _made):
    device = request.param
    if device not in _made:
        mod = module(device)
        _made[device] = (device, mod, run_cases(device, mod.CASES))
    return _made[device]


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


@pytest.mark.parametrize("reproduced", ["electrostatic"], indirect=True)
def test_cli_prints_the_table_and_checks(reproduced, tmp_path, capsys, monkeypatch):
    # the command's table and verdicts are the subject, not the paper: it prints the runs the
    # fixture made (the cases it asks for checked against them) instead of making them again
    device, mod, results = reproduced

    def run_cases(asked: str, cases, progress=None):
        assert asked == device and [c.label for c in cases] == list(results)
        return results
    monkeypatch.setattr("rig.sim.reproduce.run_cases", run_cases)
    assert main(["reproduce", "electrostatic", "--out", str(tmp_path), "--no-plots"]) == 0
    out = capsys.readouterr().out
    assert "Electrostatic actuator, 100 tau per task" in out
    assert ("[does not hold] region: the barrier law keeps its margin where the quadratic law touches, "
            "in 3 cells or more") in out
    assert "differs from the documented finding" not in out


def test_adaptive_estimates_and_observer_errors_against_the_truth(reproduced, tmp_path):
    """The adaptation plots' series: estimates against the plant's own values, observer errors."""
    device, mod, results = reproduced
    if device == "electrostatic":
        from controllers.electrostatic import NOMINAL
        r = results["blf-of sine"]
        true = mod.true_parameters(r)
        assert [true[n] for n in ("a1", "a2", "beta")] == pytest.approx(NOMINAL)  # an unspread unit
        for label in ("blf-fs sine", "blf-of sine"):
            err = mod.parameter_error(results[label])
            assert 0.2 < err[0] < 0.4  # the estimates start 30 % off, alternately up and down
            assert err[-1] < err[0]  # and adapt towards the plant's values
        v = mod.velocity_error(r)
        half = r.run.t >= r.run.t[-1] / 2
        # the observer's velocity error is a small fraction of the velocity (RMS 8.4e-4 against 0.21)
        assert (v[half] ** 2).mean() < 0.05 ** 2 * (r.run.truth["v1"][half] ** 2).mean()
        assert mod.adaptation_plot(results, tmp_path / "a.png").stat().st_size > 10_000
    elif device == "gyro":
        r = results["rbf-bs sine"]
        t, err = mod.observer_errors(r)
        assert set(err) == {"x", "y", "vx", "vy"} and all(e.size == t.size for e in err.values())
        sel = t >= mod.SKIP
        assert mod.observer_error(r) == max(abs(err["x"][sel]).max(), abs(err["y"][sel]).max())
        assert mod.estimation_plot(results, tmp_path / "e.png").stat().st_size > 10_000
    else:
        text = mod.table(results)
        for key, first in (("IAPE (m)", 0), ("IMSE (m^2)", 2), ("IMSC (V^2)", 4)):
            section = text.split(f"\n{key}\n", 1)[1].split("\n\n", 1)[0]
            for j, law in enumerate(("BC-TD", "PI")):
                (row,) = [line for line in section.splitlines() if line.startswith(f"paper Table 4 {law} ")]
                cells = row.split()[4:]
                # the paper's Table 4 beside the rig's tests 1-3; blank ("-") for the rig's own tasks
                assert cells == [_cell(mod.PAPER[t][first + j]) for t in mod.TESTS] + ["-"] * 3, row


@pytest.mark.parametrize("reproduced", ["gyro"], indirect=True)
def test_sigma_modification_keeps_a_large_gain_bounded(reproduced):
    """F = 1e7 over the reproduction's 30 tau: without sigma-modification the weights drift off
    f_m (and grow); with it they stay useful to the end of the run."""
    from rig.sim.reproduce.gyro import explained_over_time
    _, _, results = reproduced
    with_sm, without = results["rbf-fast sine"], results["rbf-fast-nosm sine"]
    assert explained_over_time(with_sm)[1][-1] > 0.3
    assert explained_over_time(without)[1][-1] < 0.0
    assert without.run.monitor["w_norm"][-1] > 3 * with_sm.run.monitor["w_norm"][-1]
