"""Each servo valve claim check fails on a crafted result that contradicts the claim."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from rig.sim.reproduce.hydraulic import (CONTESTANTS, EDGE_PERIOD, FINDINGS, IMSC_TIE, SPREAD_SEEDS, TD_NOISE_UM,
                                     checks_of, remark7, remark8, stage_errors)
from rig.sim.sweep import CONDITIONS

TASKS = ("test1", "test2", "test3", "load", *(f"spread{s}" for s in SPREAD_SEEDS))


def holding() -> dict[str, dict[str, float]]:
    """Indices for which every claim holds: BC-TD x2 better than PI (x4 in test 2), BC noise-sensitive."""
    i: dict[str, dict[str, float]] = {}
    for gains in ("paper", "tuned"):
        for t in TASKS:
            f = 4.0 if t == "test2" else 2.0
            i[f"bc-td {gains} {t}"] = {"IAPE": 1e-3, "IMSE": 1e-7, "IMSC_SpoolCmd": 1.0}
            i[f"pi {gains} {t}"] = {"IAPE": f * 1e-3, "IMSE": f * 1e-7, "IMSC_SpoolCmd": 2.0}
    i["bc-td grid sim"] = {"IAPE": 1e-3, "IMSE": 2.0e-7}   # noise adds 1e-7
    i["bc-td clean"] = {"IAPE": 1e-3, "IMSE": 1.0e-7}
    i["bc noise"] = {"IAPE": 5e-3, "IMSE": 6.0e-6}         # noise adds 5e-6
    i["bc clean"] = {"IAPE": 1e-3, "IMSE": 1.0e-6}
    return i


# PI / BC-TD IMSE per grid value of each condition, for which every condition claim holds
HOLDING_RATIOS = {"noise": (1.2, 1.3, 1.4, 1.5, 1.6), "valve": (1.0,) * 5, "friction": (1.3, 1.2, 1.3, 1.4, 1.6),
                  "spread": (1.3, 1.2, 1.1, 1.0), "rate": (1.3, 1.1, 0.9)}


def sweeps(ratios: dict[str, tuple[float, ...]] | None = None) -> dict:
    """Condition sweeps with BC-TD's IMSE 1e-9 everywhere and PI's the given multiple of it."""
    r = {**HOLDING_RATIOS, **(ratios or {})}
    return {c: {CONTESTANTS[0]: [{"IMSE": q * 1e-9} for q in r[c]],
                CONTESTANTS[1]: [{"IMSE": 1e-9} for _ in r[c]]} for c in CONDITIONS}


TUNED_WT = 34.0


def td(noisy: tuple[float, ...] = (1.0, 2.0, 30.0), clean: tuple[float, ...] = (1.0, 1.0, 1.2)) -> dict:
    """IMSE (x1e-9) at wt = tuned, 300, 1000 per noise level, for which both Result 1 claims hold."""
    return {n: [{"wt": wt, "IMSE": q * 1e-9} for wt, q in zip((TUNED_WT, 300.0, 1000.0), v)]
            for n, v in zip(TD_NOISE_UM, (clean, noisy))}


def stages(over: dict[str, tuple[float, float]] | None = None) -> dict[str, dict[str, float]]:
    """Test 3's steady error (upper, lower) per variant: 20 / 10 um (Remark 8 holds) unless in ``over``."""
    labels = [f"{law} {g}" for law in ("pi", "bc-td") for g in ("paper", "tuned")]
    return {v: dict(zip(("upper", "lower"), (over or {}).get(v, (20e-6, 10e-6)))) for v in labels}


def _checks(i: dict, sw: dict | None = None, t: dict | None = None, st: dict | None = None) -> dict:
    return checks_of(i, sw or sweeps(), t or td(), TUNED_WT, st or stages())


def test_the_holding_ratios_cover_every_grid():
    assert all(len(HOLDING_RATIOS[c]) == len(grid) for c, (_, grid) in CONDITIONS.items())


def test_all_claims_hold_on_the_holding_result():
    assert all(_checks(holding()).values())
    assert set(_checks(holding())) == set(FINDINGS)


def _outcome(i: dict, claim_start: str, sw: dict | None = None, t: dict | None = None,
             st: dict | None = None) -> bool:
    out = _checks(i, sw, t, st)
    return out[next(c for c in out if c.startswith(claim_start))]


def _fails(i: dict, claim_start: str, sw: dict | None = None, t: dict | None = None, st: dict | None = None) -> None:
    assert not _outcome(i, claim_start, sw, t, st), claim_start


@pytest.mark.parametrize("gains,claim", [("paper", "paper's gains"), ("tuned", "tuned alike: BC-TD beats PI on")])
def test_beats_fails_when_pi_wins_one_index(gains, claim):
    i = copy.deepcopy(holding())
    i[f"pi {gains} test1"]["IMSE"] = 0.5e-7  # PI better on IMSE in test 1 only
    _fails(i, claim)


def test_larger_in_test_2_fails_when_the_advantage_is_flat():
    i = copy.deepcopy(holding())
    i["pi tuned test2"].update(IAPE=2e-3, IMSE=2e-7)  # same x2 as test 1
    _fails(i, "tuned alike: BC-TD's advantage larger")


def test_square_wave_fails_when_iape_ties_at_the_edge_but_pi_has_the_lower_imse():
    # both IAPEs are the 10 mm edge itself: the old "IAPE within 30 %" check held for any law
    i = copy.deepcopy(holding())
    i["bc-td tuned test3"].update(IAPE=1e-2, IMSE=5e-7)
    i["pi tuned test3"].update(IAPE=1e-2, IMSE=3e-7)
    _fails(i, "tuned alike: BC-TD's IMSE lower than PI's on the square wave")


@pytest.mark.parametrize("task,claim", [("spread2", "tuned alike: BC-TD beats PI under"),
                                        ("load", "tuned alike: BC-TD beats PI with a 50 N load")])
def test_held_out_claims_fail_when_pi_wins_there(task, claim):
    i = copy.deepcopy(holding())
    i[f"pi tuned {task}"] = {"IAPE": 0.5e-3, "IMSE": 0.5e-7}
    _fails(i, claim)


def test_noise_claim_fails_when_bc_is_worse_without_noise_too():
    # the audit's case: BC is worse than BC-TD by the same amount with and without noise
    i = copy.deepcopy(holding())
    i["bc clean"]["IMSE"] = i["bc noise"]["IMSE"] - 1e-7
    _fails(i, "noise:")


def test_noise_claim_fails_when_noise_adds_equally_to_both():
    i = copy.deepcopy(holding())
    i["bc noise"]["IMSE"] = i["bc clean"]["IMSE"] + 1e-7
    _fails(i, "noise:")


@pytest.mark.parametrize("condition,ratios,claim", [
    # what the rig measured without noise and at 40 um: the advantage shrinks a little
    ("noise", (1.29, 1.29, 1.28, 1.25, 1.18), "conditions: LVDT noise grows"),
    ("friction", (1.3, 1.3, 1.3, 1.3, 1.3), "conditions: BC-TD's advantage grows with seal friction"),
    ("friction", (1.3, 1.3, 1.3, 1.2, 1.6), "conditions: BC-TD's advantage grows with seal friction"),
    ("spread", (1.3, 0.93, 0.54, 0.40), "conditions: BC-TD keeps its advantage under"),
    ("rate", (1.3, 1.3, 1.25), "conditions: the advantage needs the fast loop"),
])
def test_condition_claims_fail_on_a_counter_example(condition, ratios, claim):
    _fails(holding(), claim, sweeps({condition: ratios}))


@pytest.mark.parametrize("t,claim", [
    (td(noisy=(1.0, 2.0, 5.0)), "Result 1: a larger TD bandwidth worsens"),      # only x5
    (td(noisy=(1.0, 0.5, 30.0)), "Result 1: a larger TD bandwidth worsens"),     # not monotone
    # what the rig measures: the same rise without noise, so noise is not how it worsens
    (td(noisy=(1.0, 1500.0, 26000.0), clean=(1.0, 1500.0, 26000.0)), "Result 1 through the noise"),
])
def test_td_bandwidth_claims_fail_on_a_counter_example(t, claim):
    _fails(holding(), claim, t=t)


GAIN_SETS = [("paper", "paper's gains"), ("tuned", "tuned alike")]


def _imsc(bc_over_pi: float, gains: str, test: str = "test3") -> dict:
    i = copy.deepcopy(holding())
    i[f"bc-td {gains} {test}"]["IMSC_SpoolCmd"] = bc_over_pi * i[f"pi {gains} {test}"]["IMSC_SpoolCmd"]
    return i


@pytest.mark.parametrize("gains,name", GAIN_SETS)
def test_remark_7_fails_when_bc_td_spends_more_valve_effort_in_one_test(gains, name):
    _fails(_imsc(1.2, gains), remark7(name))  # BC-TD's IMSC x1.2 PI's in test 3 only


@pytest.mark.parametrize("gains,name", GAIN_SETS)
def test_remark_7_holds_within_its_tie_and_fails_just_past_it(gains, name):
    assert _outcome(_imsc(IMSC_TIE * 0.99, gains, "test1"), remark7(name))  # more, but within the tie
    _fails(_imsc(IMSC_TIE * 1.01, gains, "test1"), remark7(name))


@pytest.mark.parametrize("gains,name", GAIN_SETS)
@pytest.mark.parametrize("law", ["pi", "bc-td"])
@pytest.mark.parametrize("upper,lower", [
    (10e-6, 30e-6),  # the other way round (what the rig measures for PI with the paper's gains)
    (20.0e-6, 19.0e-6),  # a tie within the averaging spread (x1.05)
    (1e-8, 0.0),  # both below what the frames resolve (tuned BC-TD: the sensor shows the reference)
])
def test_remark_8_fails_when_one_law_is_not_worse_at_the_upper_stages(gains, name, law, upper, lower):
    _fails(holding(), remark8(name), st=stages({f"{law} {gains}": (upper, lower)}))


@pytest.mark.parametrize("gains,name", GAIN_SETS)
def test_remark_8_holds_when_both_laws_are_worse_at_the_upper_stages(gains, name):
    assert _outcome(holding(), remark8(name), st=stages({"pi paper": (30e-6, 10e-6), "bc-td tuned": (2e-6, 1e-6)}))


def test_stage_errors_take_the_steady_part_of_each_stage():
    """Square 55 +- 5 mm, high first; the error spikes after each edge (left out), then settles to
    3 um above and 1 um below: the function returns those levels, per side."""
    t = np.arange(0.0, 4 * EDGE_PERIOD, 1e-3)
    since = t % EDGE_PERIOD
    high = (t // EDGE_PERIOD) % 2 == 0
    r = np.where(high, 0.060, 0.050)
    e = np.where(since < 0.3, 5e-3, np.where(high, -3e-6, 1e-6))
    out = stage_errors(t, r, e)
    assert out["upper"] == pytest.approx(3e-6) and out["lower"] == pytest.approx(1e-6)
