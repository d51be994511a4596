"""Gyroscope plant: accuracy against solve_ivp, natural frequencies, purity."""

from __future__ import annotations

import functools
import math
import random
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from held_ivp import held_states
from same_bits import same_bits

from firmware_sim.gyro.board import Device
from firmware_sim.gyro.params import NOMINAL, GyroParams
from firmware_sim.gyro.plant import TickStepper, dynamics, make_stepper, runs_in_c, saturate

H = NOMINAL.dtau


def scripted_forces(n: int) -> list[tuple[float, float]]:
    """Steps (+-300, near the drive the closed loop uses) and sines at and off resonance."""
    out = []
    for k in range(n):
        t = k * H
        seg = int(t // 2.0) % 6
        if seg == 0:
            out.append((300.0, -200.0))
        elif seg == 1:
            out.append((-300.0, 300.0))
        elif seg == 2:
            out.append((340.0 * math.sin(4.17 * t), 600.0 * math.sin(5.11 * t)))
        elif seg == 3:   # near both resonances: the hardest case for an integrator
            out.append((30.0 * math.sin(18.2 * t), 30.0 * math.sin(23.6 * t)))
        elif seg == 4:
            out.append((0.0, 0.0))
        else:
            out.append((500.0 * math.sin(60.0 * t), -500.0 * math.sin(45.0 * t)))
    return out


@functools.cache
def held_input_reference() -> tuple[list[tuple[float, float]], list[np.ndarray]]:
    """12 model units = 12 000 ticks of :func:`scripted_forces` and solve_ivp's state after each:
    LSODA restarts wherever the held force changes, so it integrates the zero-order-held input a
    stepper does (one reference for every stepper compared with it)."""
    forces = scripted_forces(12_000)
    return forces, held_states(dynamics, forces, np.zeros(4), H, NOMINAL, method="LSODA",
                               rtol=1e-10, atol=1e-13)


@pytest.mark.slow  # solve_ivp at tight tolerances
@pytest.mark.parametrize("substeps", [1, 2])
def test_stepper_matches_solve_ivp_on_held_inputs(substeps: int) -> None:
    forces, states = held_input_reference()
    step = make_stepper(NOMINAL, H, substeps)
    s = (0.0, 0.0, 0.0, 0.0)
    worst = span = 0.0
    for u, x in zip(forces, states):
        s = step(s, *u)
        worst = max(worst, abs(s[0] - x[0]), abs(s[1] - x[1]))
        span = max(span, abs(x[0]), abs(x[1]))
    # Range = the trajectory's amplitude; issue 4 asks for 1e-4 of it.
    assert span > 0.5, "the script must excite the plant"
    assert worst < 1e-4 * span, (worst, span)


def _peak_frequencies(signal: np.ndarray, dt: float, count: int) -> list[float]:
    """The ``count`` largest spectral peaks (rad per model unit), parabolic interpolation."""
    n = len(signal)
    spec = np.abs(np.fft.rfft(signal * np.hanning(n), 8 * n))
    peaks = [i for i in range(1, len(spec) - 1) if spec[i - 1] < spec[i] >= spec[i + 1]]
    peaks = sorted(peaks, key=lambda i: spec[i], reverse=True)[:count]
    out = []
    for i in peaks:
        a, b, c = np.log(spec[i - 1:i + 2])
        out.append(2 * math.pi * (i + 0.5 * (a - c) / (a - 2 * b + c)) / (8 * n * dt))
    return sorted(out)


def test_free_response_has_the_two_natural_frequencies() -> None:
    step = make_stepper(NOMINAL, H)
    s = (1.0, 0.5, 0.0, 0.0)
    xs = []
    for _ in range(120_000):   # 120 model units: resolution 2 pi / 120 = 0.05 rad, interpolated
        s = step(s, 0.0, 0.0)
        xs.append(s[0] + s[1])
    measured = _peak_frequencies(np.array(xs), H, 2)
    a = np.zeros((4, 4))
    a[0, 2] = a[1, 3] = 1.0
    a[2:, :2] = -np.array(NOMINAL.stiffness())
    a[2:, 2:] = -np.array(NOMINAL.damping_coriolis())
    expected = sorted({round(abs(w.imag), 9) for w in np.linalg.eigvals(a)})
    assert len(expected) == 2
    for m, e in zip(measured, expected):
        assert m == pytest.approx(e, rel=2e-3)   # interpolated FFT peak: well under 0.2 %
    # The Coriolis term is in the model: the eigen-analysis moves off sqrt(eig K).
    assert expected != pytest.approx(sorted(NOMINAL.natural_frequencies()), rel=1e-6)


def test_free_response_decays_with_the_model_damping() -> None:
    step = make_stepper(NOMINAL, H)
    s = (1.0, 0.0, 0.0, 0.0)
    energy0 = 0.5 * (NOMINAL.wx2 * 1.0)
    for _ in range(100_000):
        s = step(s, 0.0, 0.0)
    x, y, vx, vy = s
    energy = 0.5 * (vx * vx + vy * vy + NOMINAL.wx2 * x * x + NOMINAL.wy2 * y * y
                    + 2 * NOMINAL.wxy * x * y)
    # damping ~0.01 per unit: energy falls by about exp(-0.01 * 100) = 0.37
    assert 0.2 < energy / energy0 < 0.6


def test_at_rest_with_no_input_stays_at_rest() -> None:
    step = make_stepper(NOMINAL, H)
    assert step((0.0, 0.0, 0.0, 0.0), 0.0, 0.0) == (0.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("force", [(100.0, 0.0), (0.0, -250.0), (300.0, 300.0)])
def test_static_deflection_k_inverse_force_is_an_equilibrium(force: tuple[float, float]) -> None:
    q = np.linalg.solve(np.array(NOMINAL.stiffness()), force)
    step = make_stepper(NOMINAL, H)
    s = (float(q[0]), float(q[1]), 0.0, 0.0)
    for _ in range(1000):
        s = step(s, *force)
    assert max(abs(s[0] - q[0]), abs(s[1] - q[1])) < 1e-12 * (1 + abs(q).max())
    assert max(abs(s[2]), abs(s[3])) < 1e-10


def test_dynamics_is_pure_and_matches_the_model() -> None:
    p = GyroParams(omega_z=0.3)
    x, u = [0.1, -0.2, 0.3, 0.4], [1.0, 2.0]
    d1, d2 = dynamics(0.0, x, u, p), dynamics(5.0, x, u, p)
    assert d1 == d2 and x == [0.1, -0.2, 0.3, 0.4]
    k, c = np.array(p.stiffness()), np.array(p.damping_coriolis())
    acc = np.array(u) - k @ x[:2] - c @ x[2:]
    assert d1[2:] == pytest.approx(list(acc))
    assert c[0, 1] - c[1, 0] == pytest.approx(-4 * p.omega_z)   # 2 Omega is skew


@pytest.mark.parametrize("value,expected", [(0.0, 0.0), (2999.0, 2999.0), (3500.0, 3000.0),
                                            (-1e9, -3000.0), (float("nan"), 0.0)])
def test_saturate(value: float, expected: float) -> None:
    assert saturate(value, 3000.0) == expected


def test_bad_substeps_raise() -> None:
    with pytest.raises(ValueError, match="substeps"):
        make_stepper(NOMINAL, H, 0)


# -- the stepper in C gives the Python stepper's bits -----------------------------------------------
# finite values far beyond a run's range, and the non-finite ones (a stepper must not hide them)
_special = st.sampled_from([0.0, -0.0, math.inf, -math.inf, math.nan])
_states = st.tuples(*[st.floats(-1e3, 1e3) | _special] * 4)
_forces = st.tuples(st.floats(-5e3, 5e3) | _special, st.floats(-5e3, 5e3) | _special)


def _pair(p: GyroParams = NOMINAL, substeps: int = 2, dt: float = H) -> tuple[TickStepper, TickStepper]:
    c, py = make_stepper(p, dt, substeps), make_stepper(p, dt, substeps, compiled=False)
    if not runs_in_c(c):
        pytest.skip("the C stepper is not built (no compiler at install)")
    assert not runs_in_c(py)
    return c, py


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32), omega=st.floats(-1.0, 1.0), substeps=st.integers(1, 5),
       s=_states, forces=st.lists(_forces, min_size=1, max_size=20))
def test_the_c_stepper_gives_the_python_steppers_bits(seed, omega, substeps, s, forces) -> None:
    p = replace(NOMINAL, omega_z=omega).spread(random.Random(seed), 0.1)
    c, py = _pair(p, substeps)
    sc = sp = s
    for f in forces:
        sc, sp = c(sc, *f), py(sp, *f)
        assert same_bits(sc, sp), (sc, sp)  # exact: the same operations in the same order


def test_the_c_comparison_can_fail() -> None:
    # a stepper that differs in one sub-step is told apart by the same comparison
    c, _ = _pair(substeps=2)
    _, py = _pair(substeps=3)
    s = (1.0, 0.5, 0.0, 0.0)
    assert not same_bits(c(s, 300.0, -200.0), py(s, 300.0, -200.0))


def test_the_c_stepper_runs_the_scripted_forces_as_python_does() -> None:
    c, py = _pair()
    sc = sp = (0.0, 0.0, 0.0, 0.0)
    for k, f in enumerate(scripted_forces(6000)):  # 6 model units: every segment of the script
        sc, sp = c(sc, *f), py(sp, *f)
        assert sc == sp, k


def test_the_c_stepper_takes_what_python_takes() -> None:
    c, py = _pair()
    assert c([1, 0, 0, 0], 2, 3) == py([1, 0, 0, 0], 2, 3)  # any 4-sequence, ints as floats
    for bad in ((1.0, 2.0, 3.0), (1.0, 2.0, 3.0, 4.0, 5.0)):
        for step in (c, py):
            with pytest.raises(ValueError):
                step(bad, 0.0, 0.0)


def test_the_board_steps_in_c_where_built() -> None:
    c, _ = _pair()
    assert runs_in_c(Device()._step) == runs_in_c(c)
