"""Hydraulic control laws, the Controller adapter, scenarios, and the paper's closed-loop results."""

from __future__ import annotations

import math
from dataclasses import fields

import pytest
from hypothesis import given, settings, strategies as st

from controllers.hydraulic import (DEFAULT_LAW, DEFAULT_SCENARIO, FRICTION, LAWS, SCENARIOS, TUNING,
                                   Controller, indices)
from controllers.hydraulic.laws import (PAPER_RIG_GAINS, PAPER_SIM_GAINS, PI, BackwardDifference,
                                        Backstepping, NumericalBackstepping, PlantModel,
                                        TrackingDifferentiator)
from firmware_sim.hydraulic.board import Device, DeviceOptions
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


# -- the backstepping laws' C core gives the Python laws' bits ---------------------------------------
BACKSTEPPING = ("bc-td", "bc")
MODEL = PlantModel()


def _same(a: object, b: object) -> bool:
    """== with NaN equal to NaN (a law driven far enough diverges alike in C and Python)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b or (a != a and b != b)


def _pair(law: str, **gains: float) -> tuple:
    c, py = LAWS[law](**gains), LAWS[law](**gains, compiled=False)
    if not c.compiled:
        pytest.skip("the hydraulic law's C core is not built (no compiler at install)")
    assert not py.compiled
    return c, py


def _state(law) -> list:
    """What a reader sees of the law: the differentiators' state (the TD's coefficients too), last."""
    names = ("v1", "v2", "_dt", "_c") if isinstance(law, Backstepping) and not isinstance(
        law, NumericalBackstepping) else ("v1", "v2")
    tds = (law._td_vel, law._td_r, law._td_a, law._td_b)
    return [[getattr(td, n, None) for n in names] for td in tds] + [law.last]


def _tick(law, m: tuple, r: tuple, dt: float) -> object:
    try:
        return law.step(m, r, dt)
    except ArithmeticError as exc:  # e.g. 0 / 0 in a V1 = 0 chamber: the same error from both
        return type(exc)


# gains: the defaults, the paper's (rig, simulation), the tuning boxes' corners, and a tiny
# k2r_max / a wide spread so that min(..., k2r_max) picks either side
_gains = st.sampled_from([dict(SCENARIOS[s].law_options) for s in sorted(SCENARIOS)]
                         + [dict(PAPER_RIG_GAINS), dict(PAPER_SIM_GAINS),
                            {g: lo for g, (lo, hi) in TUNING["bc-td"].items()},
                            {g: hi for g, (lo, hi) in TUNING["bc-td"].items()},
                            {"k2r_max": 1e-3, "bm_spread": 50.0, "delta_b": 0.01}])
# pressures: inside, at and beyond the supply and return (the orifice's both sides and zero)
_pressure = st.one_of(st.floats(-1e6, 5e6), st.sampled_from(
    [MODEL.Ps, MODEL.Pr, 0.0, MODEL.Ps + MODEL.dp_reg, MODEL.Pr - MODEL.dp_reg, 2 * MODEL.Ps]))
# dt: the tick, lost frames stretching it (1..5 ticks), and back
_tick_data = st.tuples(st.floats(-0.02, 0.12), _pressure, _pressure, st.floats(-0.01, 0.01),
                       st.sampled_from([1, 1, 1, 2, 3, 5]))


@settings(max_examples=200, deadline=None)
@given(law=st.sampled_from(BACKSTEPPING), gains=_gains, scenario=st.sampled_from(sorted(SCENARIOS)),
       k0=st.integers(0, 20000), ticks=st.lists(_tick_data, min_size=1, max_size=80))
def test_the_c_backstepping_law_gives_the_python_laws_bits(law, gains, scenario, k0, ticks) -> None:
    c, py = _pair(law, **gains)
    ref, k = SCENARIOS[scenario].reference, k0
    for y, P1, P2, off, gap in ticks:
        k += gap
        r = ref(k * 1e-3)
        m = (r[0] + off if -0.01 <= y <= 0.11 else y, P1, P2)  # near the reference, or anywhere
        assert _same(_tick(c, m, r, gap * 1e-3), _tick(py, m, r, gap * 1e-3))
        assert _same(_state(c), _state(py))


@pytest.mark.parametrize("law", BACKSTEPPING)
@pytest.mark.parametrize("m, dt", [((math.nan, 6e5, 9e5), 1e-3), ((0.05, math.inf, 9e5), 1e-3),
                                   ((0.05, 6e5, -math.inf), 1e-3), ((0.05, 6e5, 9e5), 0.0),
                                   ((0.05, 6e5, 9e5), 1e6), ((0.05, 6e5, 9e5), -1e6)])
def test_the_c_law_fails_and_diverges_as_python_does(law: str, m: tuple, dt: float) -> None:
    # NaN and inf inputs, dt = 0 (the difference divides by it), exp(-wt dt) under- and overflowing
    c, py = _pair(law)
    r = (0.055, 0.0, 0.0, 0.0)
    for k in range(4):
        assert _same(_tick(c, (0.055, 6e5, 9e5) if k == 0 else m, r, dt), _tick(py, (0.055, 6e5, 9e5) if k == 0 else m, r, dt))
        assert _same(_state(c), _state(py))


@pytest.mark.parametrize("law", BACKSTEPPING)
def test_the_c_law_runs_the_closed_loop_as_python_does(law: str) -> None:
    # through the device (sim: LVDT noise), a lost-frame gap, a reset on the way: commands, monitors
    runs = []
    for compiled in (True, False):
        ctl = Controller(law, "sim", compiled=compiled)
        if compiled and not ctl.law.compiled:
            pytest.skip("the hydraulic law's C core is not built (no compiler at install)")
        dev = Device(seed=3, options=DeviceOptions.from_mapping(SCENARIOS["sim"].device_options))
        out = []
        for k in range(2000):
            if k == 1500:
                ctl.reset()
            s = dev.sense()
            if not 700 <= k < 703:  # three sensor frames lost: one step over 4 ms
                cmd = ctl.step(s, k)
                out.append((cmd, ctl.monitor()))
            dev.apply(cmd)
            dev.step()
        runs.append(out)
    assert runs[0] == runs[1] and all(math.isfinite(m["u_raw"]) for _, m in runs[0])


@pytest.mark.parametrize("law", BACKSTEPPING)
def test_the_c_differentiators_are_the_laws_state(law: str) -> None:
    # written through the attributes (v1, v2) and reset, both laws go on alike
    c, py = _pair(law)
    r = SCENARIOS["test2"].reference
    for k in range(5):
        assert _tick(c, (0.055, 6e5, 9e5), r(k * 1e-3), 1e-3) == _tick(py, (0.055, 6e5, 9e5), r(k * 1e-3), 1e-3)
    for lw in (c, py):
        lw._td_vel.v1, lw._td_a.v2 = 0.06, -3.0
        lw._td_r.reset()
    assert c._td_r.v1 is None and c._td_vel.v1 == 0.06
    for k in range(5, 10):
        assert _tick(c, (0.055, 6e5, 9e5), r(k * 1e-3), 1e-3) == _tick(py, (0.055, 6e5, 9e5), r(k * 1e-3), 1e-3)
    assert _same(_state(c), _state(py))
    c.reset()
    assert c.last == {} and all(td.v1 is None and td.v2 == 0.0 for td in (c._td_vel, c._td_b))
    with pytest.raises(ValueError, match="wt > 0"):
        Backstepping(w_vel=0.0)


def test_the_c_backstepping_comparison_can_fail() -> None:
    # a law that differs in one operation (k3 one ulp off) is told apart by the same comparison
    c, _ = _pair("bc-td")
    _, py = _pair("bc-td", k3=math.nextafter(300.0, 301.0))
    r = SCENARIOS["test2"].reference
    runs = [[(_tick(lw, (0.055 + 1e-5 * k, 6e5, 9e5), r(k * 1e-3), 1e-3), _state(lw)) for k in range(20)]
            for lw in (c, py)]
    assert not _same(runs[0], runs[1])
