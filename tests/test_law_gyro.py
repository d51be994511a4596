"""Gyroscope laws: the observer's discretisation, the adapter, and the closed loop (issue 5)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
import scipy.linalg

from closed_loop_gyro import run
from controllers import gyro
from controllers.gyro.observer import (LEARNING, NOMINAL_C, NOMINAL_K, ObserverGains, RbfObserver,
                                       expm, model_matrix)
from firmware_sim.gyro.params import NOMINAL
from firmware_sim.gyro.plant import make_stepper

DURATION = 20.0   # model units: the a1 = a2 = 5 transient (rate ~5) is gone after the first half


def test_controller_nominal_model_is_the_plant_nominal() -> None:
    assert np.array(NOMINAL_K) == pytest.approx(np.array(NOMINAL.stiffness()))
    assert np.array(NOMINAL_C) == pytest.approx(np.array(NOMINAL.damping_coriolis()))


@pytest.mark.parametrize("h", [1e-3, 0.05, 2.0])
def test_expm_matches_scipy(h: float) -> None:
    a = model_matrix() * h
    assert np.abs(expm(a) - scipy.linalg.expm(a)).max() < 1e-9 * max(1.0, np.abs(scipy.linalg.expm(a)).max())


def test_sampled_observer_is_stable_and_unstable_gains_are_refused() -> None:
    assert RbfObserver(ObserverGains(), 1e-3).spectral_radius < 0.7
    with pytest.raises(ValueError, match="unstable"):
        RbfObserver(ObserverGains(phi=2e-4), 1e-3)


def test_observer_converges_from_a_wrong_initial_state() -> None:
    # Open loop, no disturbance, nominal plant started off X^ = 0: the estimate must
    # find position and (unmeasured) velocity; rate >= 100 per unit => 1 unit is plenty.
    obs = RbfObserver(ObserverGains(), 1e-3)
    step = make_stepper(NOMINAL, 1e-3)
    s = (0.5, -0.3, 2.0, 1.0)
    for k in range(1000):
        u = (200.0 * math.sin(4.0 * k * 1e-3), 100.0)
        obs.correct((s[0], s[1]))
        obs.predict(u)
        s = step(s, *u)
    err = [abs(a - b) for a, b in zip(s, obs.xhat)]
    assert max(err[:2]) < 1e-6 and max(err[2:]) < 1e-4, err


@pytest.mark.parametrize("bad", [{"law": "lqr"}, {"scenario": "step"}, {"a3": 1.0}, {"phii": 1.0}])
def test_controller_rejects_unknown_names(bad: dict) -> None:
    with pytest.raises(ValueError, match=str(next(iter(bad.values())) if "law" in bad or "scenario" in bad
                                           else next(iter(bad)))):
        gyro.Controller(**bad)


@pytest.mark.parametrize("law", sorted(gyro.LAWS))
def test_controller_outputs_the_command_signals_within_range(law: str) -> None:
    ctl = gyro.Controller(law)
    out = ctl.step({"PosX": 3.0, "PosY": -3.0}, 0)   # far off: the law wants a huge drive
    assert set(out) == {"ForceX", "ForceY"}
    assert all(abs(v) <= gyro.U_MAX for v in out.values())
    mon = ctl.monitor()
    assert mon["err_x"] == pytest.approx(3.0 - mon["ref_x"]) and "ref_y" in mon
    ctl.reset()
    assert ctl.monitor() == {}


def test_defaults_and_scenarios() -> None:
    assert gyro.DEFAULT_LAW == "rbf-bs" and gyro.DEFAULT_LAW in gyro.LAWS
    assert {"sine", "random", "nominal"} <= set(gyro.SCENARIOS)
    for sc in gyro.SCENARIOS.values():
        assert sc.skip == pytest.approx(sc.duration / 2)


# Issue 5: both axes track with RMS error over the second half below 2 % of the
# reference amplitude, and the observer's position-estimation error stays bounded.
# The bound 1e-3 is ten pick-off LSBs and 0.1 % of the amplitude; measured ~2e-4.
@pytest.mark.parametrize("scenario", ["sine", "random", "nominal"])
def test_rbf_bs_tracks_both_axes_under_the_papers_disturbances(scenario: str) -> None:
    r = run("rbf-bs", scenario, duration=DURATION)
    assert r.rel_x < 0.02 and r.rel_y < 0.02, r
    assert r.obs_max < 1e-3, r
    assert r.faults == 0 and r.u_max < 0.5 * gyro.U_MAX


def test_rbf_bs_survives_20_percent_parameter_error_and_pickoff_noise() -> None:
    r = run("rbf-bs", "random", duration=DURATION,
            device_options={"spread": 0.2, "noise": True, "noise_std": 1e-4})
    assert r.rel_x < 0.02 and r.rel_y < 0.02, r


def test_rbf_bs_coasts_over_lost_sensor_frames() -> None:
    r = run("rbf-bs", "sine", duration=DURATION, drop_every=10)   # 10 % of frames lost
    assert r.rel_x < 0.02 and r.rel_y < 0.02, r


def test_the_observer_law_beats_plain_pd_under_disturbance() -> None:
    # PD has no estimate of d and f_m: its error is the lumped force over its stiffness.
    bs, pd = run("rbf-bs", "sine", duration=DURATION), run("pd", "sine", duration=DURATION)
    assert pd.rms_x > 3 * bs.rms_x and pd.rms_y > 3 * bs.rms_y, (bs, pd)


def test_quantisation_matters_little() -> None:
    q, f = (run("rbf-bs", "nominal", duration=10.0, quantised=v) for v in (True, False))
    assert f.rms_x <= q.rms_x < f.rms_x + 1e-3


# -- the law's C core gives the Python law's bits ---------------------------------------------------
_REFS = gyro.SCENARIOS["sine"].reference
_OPTIONS = [{}, {"u_max": 300.0}, {"f": 1e3, "kappa": 1e-3}, {"phi": 0.0}, {"robust": 0.0, "f": 0.0},
            {"grid": 3, "f": 1e6, "kappa": 5e-8}, {"grid": 4, "width": 0.05, "f": 1e7, "kappa": 0.0}]


def _pair(law: type = gyro.RbfBackstepping, **options: float) -> tuple:
    c, py = law(**options), law(compiled=False, **options)
    if not c.compiled:
        pytest.skip("the gyro law's C core is not built (no compiler at install)")
    assert not py.compiled
    return c, py


def _state(law) -> tuple:
    o = law.obs
    torus = (o._wg, o._sigma_g, o._sbar_g) if o.gains.grid else ()
    return (law.u, o.xhat, o.innov, o.robust, o.fhat, o._w, o._sigma, o._sbar, o.w_norm,
            o.weights.tolist(), law.monitor(), *torus)


# ticks: (tick, measurement error x, y, lost frame); errors up to far off, so that the drive clips
_ticks = st.lists(st.tuples(st.integers(0, 30000), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0),
                            st.booleans()), min_size=1, max_size=60)


@settings(max_examples=200, deadline=None)
@given(law=st.sampled_from([gyro.RbfBackstepping, gyro.LinearObserverBackstepping]),
       options=st.sampled_from(_OPTIONS), ticks=_ticks)
def test_the_c_law_gives_the_python_laws_bits(law, options, ticks) -> None:
    c, py = _pair(law, **options)
    for k, ex, ey, lost in ticks:
        if lost:
            c.coast()
            py.coast()
        else:
            t = k * gyro.DT
            y = (_REFS[0](t)[0] + ex, _REFS[1](t)[0] + ey)
            mid = [r(t + 0.5 * gyro.DT) for r in _REFS]
            assert c.step(y, mid, gyro.DT) == py.step(y, mid, gyro.DT)  # exact: the same operations
        assert _state(c) == _state(py)


def test_the_c_law_runs_the_closed_loop_as_python_does() -> None:
    # the paper's task through the device, with a change of tick length and a reset on the way
    c, py = _pair()
    step = make_stepper(NOMINAL, gyro.DT)
    runs = []
    for law in (c, py):
        s, out = (0.0, 0.0, 0.0, 0.0), []
        for k in range(3000):
            dt = 2 * gyro.DT if 1000 <= k < 1100 else gyro.DT
            if k == 2000:
                law.reset()
            t = k * gyro.DT
            u = law.step((s[0], s[1]), [r(t + 0.5 * dt) for r in _REFS], dt)
            s = step(s, *u)
            out.append((u, _state(law)))
        runs.append(out)
    assert runs[0] == runs[1]


def test_the_c_comparison_can_fail() -> None:
    # a law that differs in one operation (a2 one ulp off) is told apart by the same comparison
    c, _ = _pair()
    _, py = _pair(a2=math.nextafter(5.0, 6.0))
    runs = []
    for law in (c, py):
        runs.append([(law.step((0.1, 0.2), [r((k + 0.5) * gyro.DT) for r in _REFS], gyro.DT), _state(law))
                     for k in range(20)])
    assert runs[0] != runs[1]


def test_the_learning_network_runs_in_c_with_the_python_bits() -> None:
    # the reproduction's 196 nodes (LEARNING) over the paper's task, through the device
    c, py = _pair(**LEARNING)
    assert type(py.obs) is RbfObserver and len(c.obs._wg) == LEARNING["grid"] ** 2
    step = make_stepper(NOMINAL, gyro.DT)
    runs = []
    for law in (c, py):
        s, out = (0.0, 0.0, 0.0, 0.0), []
        for k in range(1500):
            t = k * gyro.DT
            u = law.step((s[0], s[1]), [r(t + 0.5 * gyro.DT) for r in _REFS], gyro.DT)
            s = step(s, *u)
            out.append(u)
        runs.append((out, _state(law)))
    assert runs[0] == runs[1]
    assert c.obs.w_norm > 0  # the network learned something on the way


def test_the_torus_state_is_written_whole() -> None:
    c, _ = _pair(grid=3)
    with pytest.raises(ValueError, match="9 nodes"):
        c.obs._wg = [(0.0, 0.0)] * 8
    with pytest.raises(TypeError):
        c.obs._sigma_g = [0.0] * 8 + ["x"]
    c.obs._sbar_g = [0.5] * 9
    assert c.obs._sbar_g == [0.5] * 9
