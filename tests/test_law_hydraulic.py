"""Hydraulic control laws, the Controller adapter, scenarios, and the paper's closed-loop results."""

from __future__ import annotations

import math
from dataclasses import fields

import pytest

from controllers.hydraulic import (DEFAULT_LAW, DEFAULT_SCENARIO, FRICTION, LAWS, SCENARIOS, Controller,
                                   indices)
from controllers.hydraulic.laws import PI, BackwardDifference, PlantModel, TrackingDifferentiator
from firmware_sim.hydraulic.params import FC_REC, NOMINAL
from tests.closed_loop_hydraulic import run, table

SENSORS = {"Position": 0.055, "P1": 6.09e5, "P2": 9.95e5}


def test_the_laws_model_is_the_nominal_plant() -> None:
    for f in fields(PlantModel):
        assert getattr(PlantModel(), f.name) == getattr(NOMINAL, f.name), f.name
    assert FRICTION == FC_REC


@pytest.mark.parametrize("wt", [80.0, 100.0, 500.0])
@pytest.mark.parametrize("dt", [1e-3, 2e-3])
def test_td_tracks_a_ramp_and_its_slope(wt: float, dt: float) -> None:
    """On r = c t the TD's v2 -> c and v1 lags by 2 c / wt (the critically damped filter's lag).

    The input is held over each step, so both carry a sampling error of order wt * dt:
    the slope within (wt dt)^2 / 10, the lag within wt dt / 2 (measured: 1/12 and 1/8).
    """
    td, c = TrackingDifferentiator(wt), 0.3
    for k in range(round(1.0 / dt)):
        v2 = td.update(c * k * dt, dt)
    assert v2 == pytest.approx(c, rel=(wt * dt) ** 2 / 10)
    assert c * k * dt - td.v1 == pytest.approx(2 * c / wt, rel=wt * dt / 2)


def test_td_filters_noise_that_the_difference_amplifies() -> None:
    import random
    rng = random.Random(0)
    td, bd = TrackingDifferentiator(100.0), BackwardDifference()
    a, b = [], []
    for _ in range(3000):
        y = rng.gauss(0.0, 1e-5)
        a.append(td.update(y, 1e-3))
        b.append(bd.update(y, 1e-3))
    rms = [math.sqrt(sum(v * v for v in s[500:]) / len(s[500:])) for s in (a, b)]
    assert rms[1] > 10 * rms[0]


def test_pi_sign_integral_and_anti_windup() -> None:
    pi = PI()
    assert pi.step((0.050, 0, 0), (0.051, 0, 0, 0), 1e-3) == pytest.approx(90 * 1e-3 + 10 * 1e-6)
    pi.reset()
    for _ in range(1000):
        u = pi.step((0.0, 0, 0), (0.1, 0, 0, 0), 1e-3)  # saturated: 9 > 1
    assert u > 1.0 and pi.integral == 0.0


@pytest.mark.parametrize("law", sorted(LAWS))
@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_controller_commands_stay_in_range(law: str, scenario: str) -> None:
    ctrl = Controller(law, scenario)
    for k, pos in enumerate([0.0, 0.1, 0.055, 0.02, 0.09]):
        cmd = ctrl.step({**SENSORS, "Position": pos}, k)
        assert set(cmd) == {"SpoolCmd"} and -1.0 <= cmd["SpoolCmd"] <= 1.0
        mon = ctrl.monitor()
        assert {"r", "e", "u"} <= set(mon) and mon["e"] == pytest.approx(pos - mon["r"])


def test_defaults_and_lookup_errors() -> None:
    assert DEFAULT_LAW == "bc-td" and DEFAULT_SCENARIO in SCENARIOS
    with pytest.raises(ValueError, match="'lqr'"):
        Controller("lqr")
    with pytest.raises(ValueError, match="'test9'"):
        Controller(scenario="test9")
    with pytest.raises(ValueError, match="'kk1'"):
        Controller("bc-td", kk1=5.0)
    assert Controller("bc-td", k1=60.0).law.k1 == 60.0


def test_controller_reset_replays() -> None:
    ctrl = Controller()
    first = [ctrl.step({**SENSORS, "Position": 0.055 + 1e-4 * k}, k) for k in range(50)]
    ctrl.reset()
    assert [ctrl.step({**SENSORS, "Position": 0.055 + 1e-4 * k}, k) for k in range(50)] == first


def test_lost_frames_stretch_the_time_step() -> None:
    """A jump in k (lost sensor frames) is one longer step: the TDs integrate over it."""
    ctrl = Controller("pi")
    ctrl.step({**SENSORS, "Position": 0.05}, 0)
    ctrl.step({**SENSORS, "Position": 0.05}, 3)
    ref = ctrl.scenario.reference
    expected = (ref(0.0)[0] - 0.05) * 1e-3 + (ref(3e-3)[0] - 0.05) * 3e-3
    assert ctrl.law.integral == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("name, start", [("sim", 0.040), ("test1", 0.055), ("test2", 0.055), ("test3", 0.060)])
def test_scenarios_start_where_the_piston_is(name: str, start: float) -> None:
    sc = SCENARIOS[name]
    assert sc.reference(0.0)[0] == pytest.approx(start)
    assert abs(sc.device_options["x0"] - start) <= 0.005 and sc.skip == 1.0 and sc.duration >= 5.0


def test_indices() -> None:
    res = indices([1e-3, -2e-3], [0.1, -0.3])
    assert res == pytest.approx({"IAPE": 2e-3, "IMSE": 2.5e-6, "IMSC": 5.0})
    with pytest.raises(ValueError):
        indices([], [])


@pytest.fixture(scope="module")
def table4() -> dict[str, tuple[dict, dict]]:
    return {name: (a, b) for name, a, b in table()}


def test_table4_bctd_beats_pi_on_the_sines(table4: dict) -> None:
    """Table 4's shape: BC-TD better on IAPE and IMSE in tests 1 and 2, by more in test 2.

    'By more' = the ratio PI / BC-TD is larger in test 2 (paper: IAPE 1.9 -> 3.8,
    IMSE 6.0 -> 26).  The margins asserted (ratio >= 2 on IAPE) are well inside what the
    emulation gives (5.1 and 6.8 at seed 0) and well outside a tie.
    """
    ratio = {}
    for name in ("test1", "test2"):
        a, b = table4[name]
        ratio[name] = (b["IAPE"] / a["IAPE"], b["IMSE"] / a["IMSE"])
        assert ratio[name][0] > 2.0 and ratio[name][1] > 2.0, (name, ratio[name])
        assert not (a["faults"] or b["faults"])
    assert ratio["test2"][0] > ratio["test1"][0] and ratio["test2"][1] > ratio["test1"][1]


def test_table4_square_wave_ties_on_iape(table4: dict) -> None:
    """Test 3: the peak error is the 10 mm edge for both laws (paper: 1.0e-2 each); within 30 %."""
    a, b = table4["test3"]
    assert abs(a["IAPE"] - b["IAPE"]) <= 0.3 * min(a["IAPE"], b["IAPE"])
    assert 0.009 < a["IAPE"] < 0.012  # the edge itself, not a divergence


def test_fig4_bc_without_td_degrades_under_noise() -> None:
    """Fig. 4: same gains, LVDT noise; BC's differentiated derivatives cost >= 5x on IAPE, 10x on IMSE.

    (Measured at seed 0: x11 and x50.)  On this sampled plant BC is already worse without
    noise (the backward differences chatter at these gains); the noise is what it
    cannot take: ten times the noise multiplies BC's IMSE by > 2 (measured 3.9) and
    BC-TD's by < 1.2 (measured 1.06).
    """
    bctd, bc = run("bc-td", "sim"), run("bc", "sim")
    assert bc["IAPE"] > 5 * bctd["IAPE"] and bc["IMSE"] > 10 * bctd["IMSE"]
    loud = {"noise_std": 1e-4}
    l_td, l_bc = run("bc-td", "sim", device_options=loud), run("bc", "sim", device_options=loud)
    assert l_bc["IMSE"] > 2 * bc["IMSE"] and l_td["IMSE"] < 1.2 * bctd["IMSE"]
