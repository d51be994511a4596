"""Electrostatic plant: accuracy against solve_ivp, pull-in, rest, contact."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from held_ivp import held_states
from same_bits import outcome, same_bits

from controllers.electrostatic import Controller
from firmware_sim.electrostatic.board import Device
from firmware_sim.electrostatic.params import NOMINAL, SPREAD_FIELDS
from firmware_sim.electrostatic.plant import Coefficients, Stepper, dynamics


def scripted_voltages() -> list[tuple[float, float]]:
    """Steps and sines on each electrode (below pull-in), then a closed-loop sweep 0.4..1.6."""
    seq: list[tuple[float, float]] = []
    for va, vb in ((2.0, 0.0), (0.0, 0.0), (0.0, 2.3), (2.5, 0.0), (0.0, 0.0)):
        seq += [(va, vb)] * 300
    seq += [(2.4 * abs(math.sin(0.02 * k)), 0.0) for k in range(600)]
    seq += [(0.0, 2.4 * abs(math.sin(0.03 * k))) for k in range(600)]
    dev, ctl = Device(), Controller("blf-fs", "sine")
    for k in range(1500):  # voltages of a tracking run: x1 sweeps 0.4..1.6, Va/Vb up to ~12 V
        cmd = ctl.step(dev.sense(), k)
        dev.apply(cmd)
        dev.step()
        seq.append((cmd["Va"], cmd["Vb"]))
    return seq


@pytest.mark.slow  # solve_ivp at tight tolerances
def test_stepper_matches_solve_ivp() -> None:
    """Largest |x1 error| < 1e-4 of the range (x1 in 0..2: 2e-4), DOP853 at rtol 1e-10, the same
    held input.  (Radau at the same tolerances gives the same 5.4e-9, at 4x the time; LSODA's
    own error, 3.6e-8, shows through.)"""
    seq = scripted_voltages()
    stepper = Stepper(Coefficients.of(NOMINAL), NOMINAL.dtau)
    refs = held_states(dynamics, seq, [1.0, 0.0], NOMINAL.dtau, NOMINAL, method="DOP853",
                       rtol=1e-10, atol=1e-12)
    x, v = 1.0, 0.0
    worst, lo, hi = 0.0, 2.0, 0.0
    for (va, vb), ref in zip(seq, refs):
        x, v, contact = stepper.step(x, v, va, vb)
        assert contact == 0
        worst = max(worst, abs(x - float(ref[0])))
        lo, hi = min(lo, x), max(hi, x)
    assert hi - lo > 1.0, "the script must cover the range"
    print(f"largest |x1 error| {worst:.2e} over {len(seq)} ticks, x1 in {lo:.3f}..{hi:.3f}")
    assert worst < 1e-4 * 2.0, worst


@pytest.mark.parametrize("volts, pulls_in", [(2.3, False), (2.55, False), (2.65, True), (3.0, True), (20.0, True)])
def test_pull_in_one_sided(volts: float, pulls_in: bool) -> None:
    """Open-loop Va: below ~2.59 V the plate settles above 2 g0/3; above, it passes 2/3 and hits the top."""
    assert NOMINAL.pull_in_voltage == pytest.approx(2.587, abs=0.01)
    dev = Device()
    dev.apply({"Va": volts, "Vb": 0.0})
    xs = []
    for _ in range(8000):  # 80 tau: ~20 damped periods
        dev.step()
        xs.append(dev.truth()["x1"])
    if pulls_in:
        assert dev.limit_faults() == {2}
        assert min(xs) == pytest.approx(NOMINAL.d / NOMINAL.g0)
    else:
        assert not dev.limit_faults()
        assert xs[-1] > 2.0 / 3.0
        assert abs(xs[-1] - xs[-500]) < 1e-3  # settled
        # static equilibrium: (1 - x1) x1^2 = ce Va^2
        assert (1 - xs[-1]) * xs[-1] ** 2 == pytest.approx(NOMINAL.input_gain * volts ** 2, rel=1e-3)


@pytest.mark.parametrize("side", ["Va", "Vb"])
def test_pull_in_is_symmetric(side: str) -> None:
    """3 V on either electrode ends in contact with that electrode."""
    dev = Device()
    dev.apply({"Va": 0.0, "Vb": 0.0, side: 3.0})
    for _ in range(5000):
        dev.step()
    assert dev.truth()["contact"] == (-1.0 if side == "Va" else 1.0)


def test_rest_at_g0_with_no_voltage() -> None:
    dev = Device()
    for _ in range(2000):
        dev.step()
    t = dev.truth()
    assert t["x1"] == 1.0 and t["v1"] == 0.0


def test_released_plate_returns_to_g0() -> None:
    """From x1 = 0.5 at rest with no voltage, the damped spring brings it back (zeta ~ 0.5)."""
    stepper = Stepper(Coefficients.of(NOMINAL), NOMINAL.dtau)
    x, v = 0.5, 0.0
    for _ in range(3000):
        x, v, _ = stepper.step(x, v, 0.0, 0.0)
    assert abs(x - 1.0) < 1e-6


def test_substeps_grow_near_the_electrode() -> None:
    stepper = Stepper(Coefficients.of(NOMINAL), NOMINAL.dtau)
    assert stepper.substeps(1.0, 0.0, 0.0) == 1
    assert stepper.substeps(0.12, 400.0, 0.0) > 10


def test_spread_is_seeded_and_bounded() -> None:
    a = NOMINAL.spread(random.Random(3), 0.2)
    b = NOMINAL.spread(random.Random(3), 0.2)
    assert a == b and a != NOMINAL
    for f in SPREAD_FIELDS:
        assert abs(getattr(a, f) / getattr(NOMINAL, f) - 1) <= 0.2
    with pytest.raises(ValueError, match="spread"):
        NOMINAL.spread(random.Random(0), 1.5)


def test_scaled_constants() -> None:
    """w0 = 7.25e4 rad/s, slow motion ~7,250, damping ratio ~0.5 at g0 (docs/models.md)."""
    assert NOMINAL.w0 == pytest.approx(7.25e4, rel=1e-2)
    assert NOMINAL.slow_motion == pytest.approx(7254.8, rel=1e-3)
    zeta = NOMINAL.damping_gain * (1.0 + 1.0) / 2.0  # x'' + cd D(1) x' + x: D(1) = 2, w = 1
    assert zeta == pytest.approx(0.5, abs=0.01)


# -- the stepper in C gives the Python stepper's bits, and its errors ------------------------------
C0 = Coefficients.of(NOMINAL)
_eps = st.floats(0.0, 1e-3)
# anywhere in the gap, hairs from either layer, on and beyond them; any drive, beyond v_max too
_x1 = (st.floats(C0.lo, C0.hi) | st.sampled_from([C0.lo, C0.hi, 0.0, 2.0 * C0.cg, math.nan])
       | _eps.map(lambda e: C0.lo + e) | _eps.map(lambda e: C0.hi - e) | st.floats(-1.0, 3.0))
_v1 = st.floats(-50.0, 50.0) | st.sampled_from([0.0, math.inf, -math.inf, math.nan])
_volts = st.floats(0.0, 25.0)
_force = st.floats(-5.0, 5.0)


def _pair(c: Coefficients = C0, dt: float = NOMINAL.dtau) -> tuple[Stepper, Stepper]:
    cs, py = Stepper(c, dt), Stepper(c, dt, compiled=False)
    if not cs.compiled:
        pytest.skip("the C stepper is not built (no compiler at install)")
    assert not py.compiled
    return cs, py


def _alike(cs: Stepper, py: Stepper, *args: float) -> tuple[str, object]:
    a, b = outcome(cs.step, *args), outcome(py.step, *args)
    assert a[0] == b[0] and same_bits(a[1], b[1]), (args, a, b)  # exact: the same operations in order
    return b


@settings(max_examples=400, deadline=None)
@given(seed=st.integers(0, 2**32), x1=_x1, v1=_v1,
       ticks=st.lists(st.tuples(_volts, _volts, _force), min_size=1, max_size=20))
def test_the_c_stepper_gives_the_python_steppers_bits(seed, x1, v1, ticks) -> None:
    cs, py = _pair(Coefficients.of(NOMINAL.spread(random.Random(seed), 0.2)))
    for va, vb, force in ticks:
        kind, result = _alike(cs, py, x1, v1, va, vb, force)
        if kind != "ok" or result[2]:
            break  # an error, or contact: the device latches it
        x1, v1, _ = result


def test_the_c_stepper_gives_the_python_steppers_contacts() -> None:
    cs, py = _pair()
    seen = set()
    for x1, v1, va in ((0.102, -5.0, 0.0), (1.898, 5.0, 0.0), (C0.lo, 0.0, 0.0), (C0.hi, 0.0, 0.0),
                       (0.3, 0.0, 20.0), (0.11, 0.0, 0.0), (math.nan, 0.0, 0.0)):
        for vb in (0.0, 20.0):
            kind, result = _alike(cs, py, x1, v1, va, vb)
            seen.add(result[2] if kind == "ok" else kind)
    assert {-1, 0, 1} <= seen  # both electrodes and free flight are among the cases


def test_the_c_stepper_runs_a_scripted_sweep_as_python_does() -> None:
    cs, py = _pair()
    state = (1.0, 0.0)
    for va, vb in scripted_voltages():
        kind, result = _alike(cs, py, *state, va, vb, 0.01)
        assert kind == "ok" and result[2] == 0
        state = result[:2]


# each: coefficients (ck, cg, cd, ce, lo, hi), dt, (x1, v1, va, vb) and what Python raises
_RAISES = [
    ((1.0, 1.0, 0.1, 0.1, 0.1, 1.9), 1e-2, (0.0, 0.0, 0.0, 0.0), "ZeroDivisionError"),  # 1/x1
    ((1.0, 1.0, 0.1, 0.1, 0.1, 1.9), 1e-2, (2.0, 0.0, 0.0, 0.0), "ZeroDivisionError"),  # 1/(2cg - x1)
    ((1.0, 1.0, 0.0, 0.0, 0.1, 1.9), -0.3, (1.0, 0.0, 0.0, 0.0), "ZeroDivisionError"),  # dt / 0 sub-steps
    ((0.0, 1.5, 0.0, 0.0, -1.0, 3.0), 1.0, (0.5, -1.0, 0.0, 0.0), "ZeroDivisionError"),  # acc at x = 0
    ((-1.0, 1.0, 0.0, 0.0, 0.1, 1.9), 1e-2, (1.0, 0.0, 0.0, 0.0), "ValueError"),  # sqrt(-1)
    ((1.0, 1.0, 0.1, 0.1, 0.1, 1.9), 1e-2, (math.nan, 0.0, 0.0, 0.0), "ValueError"),  # int(nan)
    ((1.0, 1.0, 0.1, 0.1, 0.1, 1.9), 1e-2, (1e-200, 0.0, 1.0, 0.0), "OverflowError"),  # int(inf)
]


@pytest.mark.parametrize("coefficients, dt, args, error", _RAISES)
def test_the_c_stepper_raises_where_python_raises(coefficients, dt, args, error) -> None:
    cs, py = _pair(Coefficients(*coefficients), dt)
    assert _alike(cs, py, *args)[0] == error


def test_no_sub_steps_leave_the_state_alike() -> None:
    # a negative tick makes 1 + int(...) negative: range() does not run, in C neither
    cs, py = _pair(Coefficients(1.0, 1.0, 0.0, 0.0, 0.1, 1.9), -1.0)
    assert py.substeps(1.0, 0.0, 0.0) < 0
    assert _alike(cs, py, 1.0, 0.5, 0.0, 0.0) == ("ok", (1.0, 0.5, 0))


def test_the_c_comparison_can_fail() -> None:
    # a stepper that differs in one sub-step (here: a tick a hair longer) is told apart
    cs, _ = _pair()
    _, py = _pair(dt=NOMINAL.dtau * (1.0 + 1e-12))
    assert not same_bits(cs.step(0.5, 0.0, 2.0, 0.0), py.step(0.5, 0.0, 2.0, 0.0))


def test_the_board_steps_in_c_where_built() -> None:
    cs, _ = _pair()
    dev = Device()
    assert dev._stepper.compiled and dev._stepper.c == cs.c and dev._stepper.dt == cs.dt
