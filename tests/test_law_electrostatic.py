"""Electrostatic laws: barrier algebra, allocation, adapter, and the paper's closed-loop results."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import cantools
import pytest
from hypothesis import given, settings, strategies as st

from controllers.electrostatic import (B0, DT, LAWS, SCENARIOS, V_MAX, Controller, allocate, limits)
from controllers.electrostatic import NOMINAL as ES_NOMINAL
from controllers.electrostatic.laws import Barrier, Gains
from firmware_sim.electrostatic.board import Device, DeviceOptions
from firmware_sim.electrostatic.params import NOMINAL
from firmware_sim.electrostatic.plant import dynamics
from tests.closed_loop_electrostatic import LSB, run

DBC = Path(__file__).resolve().parents[1] / "firmware_sim" / "electrostatic" / "electrostatic.dbc"


def blf(z: float, ka: float, kb: float) -> float:
    k = kb if z > 0 else ka
    return 0.5 * math.log(k * k / (k * k - z * z))


@pytest.mark.parametrize("z", [-0.25, -0.1, -1e-3, 1e-3, 0.2, 0.55])
def test_barrier_w_is_dv1_dz1(z: float) -> None:
    b, h = Barrier(0.3, 0.6, "blf"), 1e-6
    w, g, dg = b.terms(z)
    assert w == pytest.approx((blf(z + h, 0.3, 0.6) - blf(z - h, 0.3, 0.6)) / (2 * h), rel=1e-5)
    assert w * g == pytest.approx(z ** 4, rel=1e-9)  # W (alpha - yd') = -c1 z1^4
    assert dg == pytest.approx((b.terms(z + h)[1] - b.terms(z - h)[1]) / (2 * h), rel=1e-5)


def test_virtual_control_slope_continuous_at_zero() -> None:
    """Remark 2: with z1 cubed, d g/d z1 -> 0 from both sides although ka != kb."""
    b = Barrier(0.2, 0.9, "blf")
    assert abs(b.terms(-1e-6)[2]) < 1e-11 and abs(b.terms(1e-6)[2]) < 1e-11


def test_quadratic_contrast_has_no_barrier() -> None:
    blf_, quad = Barrier(0.2, 0.2, "blf"), Barrier(0.2, 0.2, "quad")
    assert quad.terms(0.19)[0] == pytest.approx(0.19 / 0.04)
    assert blf_.terms(0.19)[0] > 10 * quad.terms(0.19)[0]


@pytest.mark.parametrize("v", [-50.0, -1.0, -1e-3, 0.0, 0.5, 3.0])
@pytest.mark.parametrize("y", [0.3, 1.0, 1.7])
def test_allocation_round_trip_and_sign(v: float, y: float) -> None:
    """Eq. (23): one voltage at a time; B0 (Vb^2/(2-y)^2 - Va^2/y^2) gives v back (within limits)."""
    va, vb = allocate(v, y)
    assert va == 0.0 or vb == 0.0
    lo, hi = limits(y)
    back = B0 * (vb ** 2 / (2 - y) ** 2 - va ** 2 / y ** 2)
    assert back == pytest.approx(min(max(v, lo), hi), rel=1e-9, abs=1e-12)
    # the sign convention of eq. (2)-(3): positive v accelerates x1 toward the bottom electrode
    acc = dynamics(0.0, [y, 0.0], [va, vb], NOMINAL)[1] - dynamics(0.0, [y, 0.0], [0.0, 0.0], NOMINAL)[1]
    assert acc == pytest.approx(back, rel=1e-2, abs=1e-12)


@given(gap=st.floats(0.0, 4e-6), vel=st.floats(-0.65, 0.65), k=st.integers(0, 20000),
       law=st.sampled_from(sorted(LAWS)))
def test_commands_always_in_range(gap: float, vel: float, k: int, law: str) -> None:
    ctl = Controller(law, "sine")
    for i in range(3):
        cmd = ctl.step({"Gap": gap, "Velocity": vel}, k + i)
        assert set(cmd) == {"Va", "Vb"}
        assert all(0.0 <= cmd[s] <= V_MAX and math.isfinite(cmd[s]) for s in cmd)


def test_adapter_rejects_unknown_names() -> None:
    with pytest.raises(ValueError, match="c3"):
        Controller("blf-fs", "sine", c3=1.0)
    with pytest.raises(ValueError, match="pid"):
        Controller("pid")
    with pytest.raises(ValueError, match="sinus"):
        Controller("blf-fs", "sinus")


def test_reset_repeats_the_run() -> None:
    ctl = Controller("blf-of", "sp0.3")
    sensors = [{"Gap": 2e-6 * (1 - 1e-3 * k), "Velocity": 0.0} for k in range(50)]
    a = [ctl.step(s, k) for k, s in enumerate(sensors)]
    ctl.reset()
    assert [ctl.step(s, k) for k, s in enumerate(sensors)] == a
    assert {"yd", "z1", "beta_hat"} <= set(ctl.monitor())


def test_lsbs_and_dt_match_the_dbc_and_device() -> None:
    db = cantools.database.load_file(str(DBC))
    sig = {s.name: s for m in db.messages for s in m.signals}
    for name, lsb in LSB.items():
        assert sig[name].scale == lsb
    assert DT == Device().dt == Controller.dt


def test_scenarios_barriers_contain_their_references() -> None:
    for sc in SCENARIOS.values():
        ys = [sc.reference(0.05 * i)[0] for i in range(int(sc.duration / 0.05))]
        ka, kb = sc.law_options["ka"], sc.law_options["kb"]
        assert min(ys) - ka == pytest.approx(0.1, abs=1e-3)  # ka = yd_min - d/g0
        assert max(ys) + kb == pytest.approx(1.9, abs=1e-3)  # kb = 2 - d/g0 - yd_max


# Closed loop, 40 tau per task (4,000 ticks; the paper's 100 tau changes nothing but the tail).
# Thresholds: margin > 0.1 g0 = half the designed distance of the 0.3/1.7 set points from the
# layer (0.2 g0): a transient using more than that would be a near miss; final error (mean
# |e| over the last 10 tau) < 5e-3 (0.5 % of g0; measured <= 1.7e-3), and the
# error 12 tau after the transition, halved at least by 40 tau (it decays: slowest, sp0.6
# output feedback, 5.3e-3 -> 1.7e-3 -> 5.5e-5 at 100 tau); estimates start 30 % off.
TASKS = ["sp0.3", "sp0.6", "sp1.4", "sp1.7", "sine"]


@pytest.mark.parametrize("law", ["blf-fs", "blf-of"])
@pytest.mark.parametrize("scenario", TASKS)
def test_barrier_law_tracks_without_contact(law: str, scenario: str) -> None:
    r = run(law, scenario, 40.0)
    assert not r.contact and r.barrier_ok
    assert r.min_margin > 0.1, r
    assert r.final_error < 5e-3, r
    first = run(law, scenario, 12.0 + SCENARIOS[scenario].skip)
    assert r.final_error < first.final_error / 2 or r.final_error < 1e-3, (first, r)


@pytest.mark.parametrize("law", ["blf-fs", "blf-of"])
@pytest.mark.parametrize("scenario, n", [("noise0.005", 0.005), ("noise0.01", 0.01)])
def test_noise_stays_inside_narrowed_barrier(law: str, scenario: str, n: float) -> None:
    """Section VI-C: the filtered error stays inside (-ka + delta, kb - delta); error noise-sized (< n)."""
    r = run(law, scenario, 40.0)
    assert r.barrier_ok and not r.contact and r.min_margin > 0.1
    assert r.final_error < n, r


def test_quadratic_law_comes_closer_or_hits() -> None:
    """Contrast: fast move to 1.7 under an unmodelled load toward the bottom electrode."""
    blf_ = run("blf-of", "sp1.7-load", 40.0)
    quad = run("quad-of", "sp1.7-load", 40.0)
    assert not blf_.contact and blf_.min_margin > 0.1
    assert quad.min_margin < blf_.min_margin / 2, (blf_, quad)


# -- the output-feedback laws' C core gives the Python laws' bits -----------------------------------
def _same(a: object, b: object) -> bool:
    """== with NaN equal to NaN (a law driven far enough diverges alike in C and Python)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b or (a != a and b != b)


def _of_pair(law: str, gains: Gains, lim) -> tuple:
    c, py = LAWS[law](gains, ES_NOMINAL, lim), LAWS[law](gains, ES_NOMINAL, lim, compiled=False)
    if not c.compiled:
        pytest.skip("the electrostatic law's C core is not built (no compiler at install)")
    assert not py.compiled
    return c, py


def _of_state(law) -> list:
    return [law.theta, law.rho, law.xi, law.Xi, law.lam, law.last]


# gains: the scenarios' (barriers, low-pass, margin) and a narrow barrier that the floor catches;
# limits: the adapter's, none, and a narrow band that clips most drives
_of_gains = st.sampled_from([replace(Gains(), **SCENARIOS[s].law_options)
                             for s in ("sine", "sp0.3", "sp1.7", "noise0.01", "hold")]
                            + [replace(Gains(), ka=0.05, kb=0.05)])
_of_limits = st.sampled_from([limits, None, lambda y: (-0.5 * y, 0.5)])


@settings(max_examples=200, deadline=None)
@given(law=st.sampled_from(["blf-of", "quad-of"]), gains=_of_gains, lim=_of_limits,
       scenario=st.sampled_from(["sine", "sp1.7-fast"]), k0=st.integers(0, 20000),
       errors=st.lists(st.floats(-0.3, 0.3), min_size=1, max_size=60))
def test_the_c_output_feedback_law_gives_the_python_laws_bits(law, gains, lim, scenario, k0, errors) -> None:
    c, py = _of_pair(law, gains, lim)
    ref = SCENARIOS[scenario].reference
    for k, e in enumerate(errors, k0):
        r = ref(k * DT)
        y = min(max(r[0] + e, 0.02), 1.98)
        assert _same(c.step((y, 0.0), r, DT), py.step((y, 0.0), r, DT))
        assert _same(_of_state(c), _of_state(py))


@pytest.mark.parametrize("law", ["blf-of", "quad-of"])
def test_the_c_law_runs_the_closed_loop_as_python_does(law: str) -> None:
    # through the device, with the noise variant's filter, a reset on the way: commands and monitors
    runs = []
    for compiled in (True, False):
        ctl = Controller(law, "noise0.01")
        ctl.law = LAWS[law](ctl.gains, ES_NOMINAL, limits, compiled=compiled)
        if compiled and not ctl.law.compiled:
            pytest.skip("the electrostatic law's C core is not built (no compiler at install)")
        options = {**SCENARIOS["noise0.01"].device_options, "sense_velocity": False}
        dev, out = Device(seed=3, options=DeviceOptions.from_mapping(options)), []
        for k in range(1500):
            if k == 1000:
                ctl.reset()
            cmd = ctl.step(dev.sense(), k)
            dev.apply(cmd)
            dev.step()
            out.append((cmd, ctl.monitor()))
        runs.append(out)
    assert runs[0] == runs[1] and all(math.isfinite(m["v"]) for _, m in runs[0])


def test_the_c_output_feedback_comparison_can_fail() -> None:
    # a law that differs in one operation (c2 one ulp off) is told apart by the same comparison
    g = replace(Gains(), **SCENARIOS["sine"].law_options)
    c, _ = _of_pair("blf-of", g, limits)
    _, py = _of_pair("blf-of", replace(g, c2=math.nextafter(g.c2, 11.0)), limits)
    ref = SCENARIOS["sine"].reference
    runs = [[(law.step((1.05, 0.0), ref(k * DT), DT), _of_state(law)) for k in range(20)] for law in (c, py)]
    assert not _same(runs[0], runs[1])
