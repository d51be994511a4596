"""rig tune: one procedure for every law; deterministic per seed; gains files read back."""

from __future__ import annotations

import pytest

from rig.errors import ConfigError
from rig.sim.tune import load_gains, population_size, tune, write_gains

# a small budget on a shortened training task: 10 lockstep runs of 1.2 s each per tuning
SMALL = {"budget": 10, "duration": 1.2}


@pytest.fixture(scope="module")
def tuned_pi():
    return tune("hydraulic", "pi", seed=3, **SMALL)


@pytest.mark.slow  # a tuning run: ~4 s of CPU
def test_tuning_is_deterministic_per_seed_and_spends_exactly_its_budget(tuned_pi):
    a = tuned_pi
    b = tune("hydraulic", "pi", seed=3, **SMALL)
    c = tune("hydraulic", "pi", seed=4, **SMALL)
    assert a.gains == b.gains and a.history == b.history and a.cost == b.cost
    assert c.gains != a.gains
    assert a.evaluations == a.population * a.generations == 10
    assert a.history == sorted(a.history, reverse=True) and a.cost == a.history[-1]


@pytest.mark.slow  # a tuning run: ~4 s of CPU
def test_every_law_gets_the_same_population_and_generations_for_a_budget(tuned_pi):
    pi = tuned_pi
    bctd = tune("hydraulic", "bc-td", seed=0, **SMALL)
    assert (pi.evaluations, pi.population, pi.generations) == (bctd.evaluations, bctd.population,
                                                               bctd.generations)
    assert set(bctd.gains) == {"k1", "k2", "k3", "wt", "w_vel"} and set(pi.gains) == {"kp", "ki"}
    assert population_size(80) == 10 and population_size(1000) == 16


@pytest.mark.slow  # a tuning run: ~4 s of CPU
def test_gains_file_round_trip_and_refusals(tmp_path, tuned_pi):
    res = tuned_pi
    path = write_gains(tmp_path / "g.toml", res)
    g = load_gains(path)
    assert (g.device, g.controller, g.gains) == ("hydraulic", "pi", res.gains)
    assert g.tuning["evaluations"] == 10 and g.tuning["scenario"] == "train"
    bad = tmp_path / "bad.toml"
    bad.write_text('device = "hydraulic"\ncontroller = "pi"\n[gains]\nkq = 1.0\n')
    with pytest.raises(ConfigError, match="kq"):
        load_gains(bad)
    bad.write_text('device = "hydraulic"\n')
    with pytest.raises(ConfigError, match="controller"):
        load_gains(bad)
    with pytest.raises(ConfigError, match="too small"):
        tune("hydraulic", "pi", budget=4)
    with pytest.raises(ConfigError, match="no tuning space"):
        tune("gyro", "rbf-bs", budget=10)


@pytest.mark.slow
def test_cli_writes_a_gains_file_that_reproduce_takes(tmp_path, monkeypatch, capsys):
    import rig.sim.tune
    from rig.cli.main import main

    real = rig.sim.tune.tune
    monkeypatch.setattr(rig.sim.tune, "tune", lambda *a, **k: real(*a, **{**k, "duration": 1.2}))
    out = tmp_path / "pi.toml"
    assert main(["tune", "hydraulic", "--controller", "pi", "--budget", "10", "--out", str(out),
                 "--quiet"]) == 0
    assert "10 evaluations" in capsys.readouterr().out
    from rig.sim.reproduce.hydraulic import variants
    assert variants([out])["pi tuned"] == ("pi", load_gains(out).gains)
