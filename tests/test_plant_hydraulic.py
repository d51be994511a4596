"""Servo valve cylinder plant: accuracy against solve_ivp, physics sanity, parameters."""

from __future__ import annotations

import math
import random
from dataclasses import fields, replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from firmware_sim.hydraulic.params import BETA_SIM, F_LOAD_REC, FC_REC, NOMINAL, HydraulicParams
from firmware_sim.hydraulic.plant import (HydraulicPlant, _expm2, dynamics, equilibrium_pressures,
                                           initial_state)

# Scripted spool commands: (duration s, constant u) or (duration, (offset, amplitude, Hz)).
# Steps of both signs up to full spool, then sines; the piston travels 4..96 mm of the 100 mm
# stroke without touching a stop (asserted), so both integrators see smooth dynamics.
SCRIPT = [(0.1, 0.0), (0.25, -0.5), (0.05, -1.0), (0.35, 0.6), (0.05, 1.0),
          (0.3, (-0.3, 0.5, 3.0)), (0.3, (0.0, 0.4, 8.0)), (0.2, -0.7), (0.1, 0.0)]
DT = 1e-3


def scripted(k: int) -> float:
    t, t0 = k * DT, 0.0
    for duration, u in SCRIPT:
        if t < t0 + duration - 1e-12:
            if isinstance(u, tuple):
                return u[0] + u[1] * math.sin(2 * math.pi * u[2] * (t - t0))
            return u
        t0 += duration
    return 0.0


@pytest.mark.parametrize("beta", [NOMINAL.beta, BETA_SIM])
def test_stepper_matches_solve_ivp(beta: float) -> None:
    """Largest position error below 1e-4 of the 0.1 m stroke (10 um), per issue 4.

    solve_ivp (LSODA, which switches to BDF where the pressures are stiff; rtol 1e-10) restarts
    each 1 ms tick with the same held command, so both integrate the same piecewise-constant
    input.  LSODA's reference differs from Radau's at the same tolerance by under 1e-11 m
    here, at a twentieth of the CPU time.
    """
    p = replace(NOMINAL, beta=beta)
    x0 = initial_state(p, 0.05)
    plant = HydraulicPlant(p)
    plant.reset(x0)
    n = round(sum(d for d, _ in SCRIPT) / DT)
    y, worst, lo, hi = np.array(x0), 0.0, 1.0, 0.0
    atol = [1e-12, 1e-10, 1e-3, 1e-3, 1e-12, 1e-9]
    for k in range(n):
        u = scripted(k)
        ours = plant.step(u)
        sol = solve_ivp(dynamics, (k * DT, (k + 1) * DT), y, method="LSODA", rtol=1e-10,
                        atol=atol, args=(u, p))
        assert sol.success, sol.message
        y = sol.y[:, -1]
        worst = max(worst, abs(y[0] - ours[0]))
        lo, hi = min(lo, ours[0]), max(hi, ours[0])
    assert 0.0 < lo < 0.01 and 0.09 < hi < p.L  # covered the stroke, never at a stop
    assert worst < 1e-4 * p.L, f"largest position error {worst:.3e} m"


@pytest.mark.parametrize("xp", [0.01, 0.05, 0.09])
@pytest.mark.parametrize("load", [0.0, 50.0])
def test_holds_position_with_centred_spool(xp: float, load: float) -> None:
    p = replace(NOMINAL, F_load=load)
    plant = HydraulicPlant(p)
    plant.reset(initial_state(p, xp))
    for _ in range(2000):
        x = plant.step(0.0)
    assert abs(x[0] - xp) < 1e-9 and abs(x[1]) < 1e-9


@pytest.mark.parametrize("u", [-1.0, -0.2, -0.02, 0.02, 0.2, 1.0])
def test_moves_with_the_sign_of_the_command(u: float) -> None:
    plant = HydraulicPlant(NOMINAL)
    plant.reset(initial_state(NOMINAL, 0.05))
    for _ in range(50):
        x = plant.step(u)
    assert math.copysign(1.0, x[0] - 0.05) == math.copysign(1.0, u)
    assert abs(x[0] - 0.05) > 1e-5 * abs(u) / 0.02


def test_speed_grows_with_the_command() -> None:
    speeds = []
    for u in (0.1, 0.3, 0.9):
        plant = HydraulicPlant(NOMINAL)
        plant.reset(initial_state(NOMINAL, 0.05))
        for _ in range(30):
            x = plant.step(u)
        speeds.append(x[1])
    assert speeds[0] < speeds[1] < speeds[2]


@pytest.mark.parametrize("u, stop", [(1.0, NOMINAL.L), (-1.0, 0.0)])
def test_stops_at_the_end_stops(u: float, stop: float) -> None:
    """Inelastic stop: position clamped, velocity zero, pressures keep evolving within [Pr, Ps]."""
    plant = HydraulicPlant(NOMINAL)
    plant.reset(initial_state(NOMINAL, 0.05))
    pressures = []
    for _ in range(1000):
        x = plant.step(u)
        assert 0.0 <= x[0] <= NOMINAL.L
        assert NOMINAL.Pr <= x[2] <= NOMINAL.Ps and NOMINAL.Pr <= x[3] <= NOMINAL.Ps
        pressures.append(x[2])
    assert x[0] == stop and x[1] == 0.0
    # Driving into the stop, the pushing chamber goes to supply, the other to return.
    high, low = (x[2], x[3]) if u > 0 else (x[3], x[2])
    assert high > 0.99 * NOMINAL.Ps and low < NOMINAL.Pr + 0.02 * NOMINAL.Ps
    # and it leaves the stop again when the command reverses
    for _ in range(50):
        x = plant.step(-u)
    assert 0.0 < x[0] < NOMINAL.L


@pytest.mark.parametrize("force", [-100.0, 0.0, 80.0])
def test_equilibrium_pressures_balance_the_force(force: float) -> None:
    p1, p2 = equilibrium_pressures(NOMINAL, force)
    assert NOMINAL.A1 * p1 - NOMINAL.A2 * p2 == pytest.approx(force, abs=1e-6)
    assert (NOMINAL.Ps - p1) / (p2 - NOMINAL.Pr) == pytest.approx((NOMINAL.A1 / NOMINAL.A2) ** 2)


def test_dynamics_is_pure_and_matches_the_model() -> None:
    x = initial_state(NOMINAL, 0.05)
    d1 = dynamics(0.0, x, 0.3, NOMINAL)
    d2 = dynamics(5.0, x, 0.3, NOMINAL)
    assert d1 == d2
    assert d1[4] == x[5] and d1[5] == pytest.approx(NOMINAL.wv ** 2 * 0.3)
    assert d1[1] == pytest.approx((NOMINAL.A1 * x[2] - NOMINAL.A2 * x[3]) / NOMINAL.m, abs=1e-6)


def test_hydraulic_frequency_of_plants_md() -> None:
    """docs/models.md: about 1,050 rad/s at mid stroke with beta = 6e8 (half of it at 1.5e8)."""
    assert replace(NOMINAL, beta=BETA_SIM).hydraulic_frequency() == pytest.approx(1050, rel=0.01)
    assert NOMINAL.hydraulic_frequency() == pytest.approx(1050 / 2, rel=0.01)


@pytest.mark.parametrize("h", [5e-5, 1e-4, 5e-4, 1e-3])
def test_spool_transition_matrix_is_exact(h: float) -> None:
    a = (0.0, 1.0, -NOMINAL.wv ** 2, -2 * NOMINAL.zv * NOMINAL.wv)
    ref = expm(np.array([[a[0], a[1]], [a[2], a[3]]]) * h)
    assert np.allclose(np.array(_expm2(a, h)).reshape(2, 2), ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("fraction", [0.0, 0.05, 0.2])
def test_spread_is_seeded_and_bounded(fraction: float) -> None:
    a = NOMINAL.spread(random.Random(3), fraction)
    assert a == NOMINAL.spread(random.Random(3), fraction)
    changed = 0
    for f in fields(HydraulicParams):
        base, new = getattr(NOMINAL, f.name), getattr(a, f.name)
        if base:
            assert abs(new / base - 1.0) <= fraction + 1e-12
            changed += new != base
    assert a.Ps == NOMINAL.Ps and a.L == NOMINAL.L and a.pos_bits == NOMINAL.pos_bits
    assert (changed > 5) == (fraction > 0)
    if fraction:
        assert a != NOMINAL.spread(random.Random(4), fraction)


def test_spread_rejects_a_bad_fraction() -> None:
    with pytest.raises(ValueError, match="1.5"):
        NOMINAL.spread(random.Random(0), 1.5)


def test_stepper_rejects_bad_settings() -> None:
    with pytest.raises(ValueError):
        HydraulicPlant(NOMINAL, substeps=0)
    with pytest.raises(ValueError, match="6 values"):
        HydraulicPlant(NOMINAL).reset([0.0, 0.0])


# -- the stepper in C gives the Python stepper's bits -----------------------------------------------
# states anywhere a run can take them: within the stroke and at its stops, pressures within and at
# their limits; spool commands beyond full; friction and load on
_states = st.tuples(st.sampled_from([0.0, NOMINAL.L]) | st.floats(-1e-3, NOMINAL.L + 1e-3),
                    st.floats(-2.0, 2.0), st.floats(NOMINAL.Pr, NOMINAL.Ps), st.floats(NOMINAL.Pr, NOMINAL.Ps),
                    st.floats(-1.2, 1.2), st.floats(-2e3, 2e3))
_params = st.builds(lambda fc, load, beta: replace(NOMINAL, Fc=fc, F_load=load, beta=beta),
                    st.sampled_from([0.0, FC_REC]), st.sampled_from([0.0, F_LOAD_REC]),
                    st.sampled_from([NOMINAL.beta, BETA_SIM]))


def _pair(p: HydraulicParams, substeps: int = 10) -> tuple[HydraulicPlant, HydraulicPlant]:
    c, py = HydraulicPlant(p, substeps=substeps), HydraulicPlant(p, substeps=substeps, compiled=False)
    if not c.compiled:
        pytest.skip("the C stepper is not built (no compiler at install)")
    assert not py.compiled
    return c, py


@settings(max_examples=300, deadline=None)
@given(p=_params, x=_states, us=st.lists(st.floats(-1.5, 1.5), min_size=1, max_size=20),
       fd=st.floats(-50.0, 50.0))
def test_the_c_stepper_gives_the_python_steppers_bits(p, x, us, fd) -> None:
    c, py = _pair(p)
    c.reset(x)
    py.reset(x)
    for u in us:
        assert c.step(u, fd) == py.step(u, fd)  # exact: the same operations in the same order


def test_the_c_comparison_can_fail() -> None:
    # a stepper that differs in one sub-step is told apart by the same comparison
    c, _ = _pair(NOMINAL, substeps=10)
    _, py = _pair(NOMINAL, substeps=9)
    x = initial_state(NOMINAL, 0.05)
    c.reset(x)
    py.reset(x)
    assert c.step(0.5) != py.step(0.5)


def test_the_c_stepper_runs_a_scripted_stroke_as_python_does() -> None:
    c, py = _pair(NOMINAL)
    n = round(sum(d for d, _ in SCRIPT) / DT)
    assert [c.step(scripted(k)) for k in range(n)] == [py.step(scripted(k)) for k in range(n)]


def test_a_zero_mass_fails_alike_in_c_and_python() -> None:
    for plant in _pair(replace(NOMINAL, m=0.0)):
        with pytest.raises(ZeroDivisionError):
            plant.step(0.5)
