"""Electrostatic plant: accuracy against solve_ivp, pull-in, rest, contact."""

from __future__ import annotations

import math
import random

import pytest
from scipy.integrate import solve_ivp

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
    """Largest |x1 error| < 1e-4 of the range (x1 in 0..2: 2e-4), Radau at rtol 1e-10, same ZOH input."""
    seq = scripted_voltages()
    stepper = Stepper(Coefficients.of(NOMINAL), NOMINAL.dtau)
    x, v = 1.0, 0.0
    ref = [1.0, 0.0]
    dt = NOMINAL.dtau
    worst, lo, hi = 0.0, 2.0, 0.0
    for k, (va, vb) in enumerate(seq):
        x, v, contact = stepper.step(x, v, va, vb)
        assert contact == 0
        sol = solve_ivp(dynamics, (k * dt, (k + 1) * dt), ref, method="Radau", rtol=1e-10, atol=1e-12,
                        args=((va, vb), NOMINAL))
        ref = [float(sol.y[0, -1]), float(sol.y[1, -1])]
        worst = max(worst, abs(x - ref[0]))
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
