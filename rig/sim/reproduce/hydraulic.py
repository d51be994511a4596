"""Servo valve board (Wang et al. 2022): Table 4 and Fig. 4, on the emulated rig, compared fairly.

Every law runs with the paper's gains and with gains from one tuning procedure that is
the same for every law (``rig/sim/tune.py``: same cost, budget, optimiser and training task;
the tuned gains are committed in ``rig/sim/reproduce/gains/``).  BC-TD also runs with the
project's earlier hand-grid gains (the law's defaults, which ``rig run`` uses).  Every
variant is evaluated on tasks none was tuned on: tests 1-3 (seal friction), the noisy
simulation task, +-20 % parameter spread (two seeded plants) and a 50 N load.

The condition sweeps (``rig.sim.sweep.condition_sweep``: LVDT noise, valve bandwidth, seal
friction, parameter spread, control rate, one at a time on test 2) say where BC-TD's
advantage over the tuned PI appears or grows (:func:`conditions_table` names it).

Each paper claim is a function of the indices and the sweeps (:func:`checks_of`), so a
crafted result can show that it fails (tests/test_claims_hydraulic.py).  :data:`FINDINGS` is what this
model says about each claim; the tests hold the reproduction to it.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Mapping

import numpy as np

from controllers.hydraulic import PAPER_GAINS
from rig.sim.reproduce import Case, CaseResult, figure, format_table, save, step_metrics, tuned_gains

TESTS = ("test1", "test2", "test3")
LOAD_N = 50.0  # the arm's gravity at the piston, N [rec] (F_LOAD_REC)
SPREAD = 0.2
SPREAD_SEEDS = (1, 2)
TASKS: dict[str, tuple[str, dict, int]] = {  # label -> scenario, device options, seed
    **{t: (t, {}, 0) for t in TESTS},
    "sim": ("sim", {}, 0),
    **{f"spread{s}": ("test2", {"spread": SPREAD}, s) for s in SPREAD_SEEDS},
    "load": ("test2", {"load": LOAD_N}, 0),
}
HELD_OUT = ("sim", "spread", "load")
# Table 4 [paper]: IAPE (m), IMSE (m^2), IMSC (V^2) for BC-TD / PI, tests 1-3 (Figs. 6-8); the
# paper gives no index for the rig's other tasks.  Its text after Table 4 says PI's test-3 IMSE
# is 3.94e-6, the table 3.49e-6: the table's is used.
PAPER = {
    "test1": (1.7e-3, 3.2e-3, 8.21e-7, 4.91e-6, 1.24, 22.4),
    "test2": (1.1e-3, 4.2e-3, 3.31e-7, 8.63e-6, 5.09, 10.1),
    "test3": (1.0e-2, 1.0e-2, 2.37e-6, 3.49e-6, 2.17, 5.99),
}
EDGE_PERIOD = 2.5  # s: test 3's square wave, 0.2 Hz, an edge every 2.5 s
CONTESTANTS = ("pi tuned", "bc-td tuned")  # the condition sweeps compare the laws tuned alike
RIG_FRICTION = 20.0  # N, the seal friction of tests 1-3 (the sweeps' baseline)
# Remark 7: BC-TD's IMSC may exceed PI's by this much and still count as "not increased": a law that
# tracks the same reference commands nearly the same valve flow, so a few % is the same effort; the
# paper's own ratios (Table 4) are 0.06-0.5, far below it.
IMSC_TIE = 1.05
# Remark 8: a stage's steady part is its last half (1.25 s), x8 the tuned laws' 2 % settling (~0.16 s)
# so the edge's transient is out, and long enough to average PI's friction hunting; "upper worse"
# needs x1.1 or more, so a tie within the averaging spread does not count as an asymmetry.
STEADY_PART = 0.5
ASYMMETRY = 1.1


def variants(gains_files: list[Path] | None = None) -> dict[str, tuple[str, dict[str, float]]]:
    """Label -> (law, gains): the paper's and the tuned gains per law, and BC-TD's hand grid."""
    tuned = tuned_gains("hydraulic", gains_files)
    out: dict[str, tuple[str, dict[str, float]]] = {}
    for law in ("pi", "bc-td"):
        out[f"{law} paper"] = (law, dict(PAPER_GAINS[law]))
        if law == "bc-td":
            out["bc-td grid"] = (law, {})
        if law in tuned:
            out[f"{law} tuned"] = (law, dict(tuned[law].gains))
    return out


def cases(gains_files: list[Path] | None = None) -> list[Case]:
    out = [Case(f"{v} {task}", law, sc, seed=seed, device_options=opts, gains=g)
           for v, (law, g) in variants(gains_files).items() for task, (sc, opts, seed) in TASKS.items()]
    # the noise study: BC and BC-TD with the same (grid) gains, with and without LVDT noise
    return out + [Case("bc noise", "bc", "sim"), Case("bc clean", "bc", "sim", device_options={"noise": False}),
                  Case("bc-td clean", "bc-td", "sim", device_options={"noise": False})]


CASES = cases()

Indices = Mapping[str, Mapping[str, float]]
Stages = Mapping[str, Mapping[str, float]]  # variant -> test 3's steady error, "upper" / "lower" (m)


def beats(i: Indices, a: str, b: str, tests: tuple[str, ...]) -> bool:
    """``a`` has lower IAPE and IMSE than ``b`` on every task of ``tests``."""
    return all(i[f"{a} {t}"][k] < i[f"{b} {t}"][k] for t in tests for k in ("IAPE", "IMSE"))


def advantage(i: Indices, a: str, b: str, test: str) -> float:
    """How many times lower ``a``'s IMSE is than ``b``'s on ``test`` (>1: ``a`` better)."""
    return i[f"{b} {test}"]["IMSE"] / i[f"{a} {test}"]["IMSE"]


def imsc_not_larger(i: Indices, a: str, b: str, tests: tuple[str, ...]) -> bool:
    """``a``'s IMSC is at most :data:`IMSC_TIE` x ``b``'s on every task of ``tests`` (Remark 7)."""
    return all(i[f"{a} {t}"]["IMSC_SpoolCmd"] <= IMSC_TIE * i[f"{b} {t}"]["IMSC_SpoolCmd"] for t in tests)


def stage_errors(t: np.ndarray, r: np.ndarray, e: np.ndarray) -> dict[str, float]:
    """Test 3's steady error: mean |e| over the last :data:`STEADY_PART` of each constant stage,
    pooled over the upper stages and over the lower ones (m)."""
    tails: dict[str, list[np.ndarray]] = {"upper": [], "lower": []}
    mid = 0.5 * (float(np.max(r)) + float(np.min(r)))
    for n in range(int(round(t[-1] / EDGE_PERIOD))):
        sel = (t >= (n + 1 - STEADY_PART) * EDGE_PERIOD) & (t < (n + 1) * EDGE_PERIOD)
        tails["upper" if np.mean(r[sel]) > mid else "lower"].append(np.abs(e[sel]))
    return {k: float(np.mean(np.concatenate(v))) for k, v in tails.items()}


@lru_cache(maxsize=1)
def position_step() -> float:
    """The position's resolution on the frames (m): the DBC's scale of ``HYD_Sensors.Position``."""
    from rig.protocol import load_database
    return float(load_database("hydraulic").get_message_by_name("HYD_Sensors").get_signal_by_name("Position").scale)


def upper_worse(stages: Stages, v: str) -> bool:
    """Remark 8 for variant ``v``: its upper stages' steady error x :data:`ASYMMETRY` or more its lower's,
    and one the frames resolve (a tenth of the position step or more: one step on a tenth of the samples)."""
    up = stages[v]["upper"]
    return up >= ASYMMETRY * stages[v]["lower"] and up >= 0.1 * position_step()


def remark7(gains: str) -> str:
    return f"Remark 7, {gains}: BC-TD's IMSC not above PI's (x{IMSC_TIE:g}) in tests 1-3"


def remark8(gains: str) -> str:
    return (f"Remark 8, {gains}: test 3's steady error x{ASYMMETRY:g} or more at the upper stages than at "
            "the lower, both laws")


def noise_sensitivity(i: Indices, law: str) -> float:
    """IMSE added by the LVDT noise: the noisy run minus the same run without noise (m^2)."""
    noisy = i["bc-td grid sim" if law == "bc-td" else f"{law} noise"]["IMSE"]
    return noisy - i[f"{law} clean"]["IMSE"]


Sweeps = Mapping[str, Mapping[str, list[Mapping[str, float]]]]


@lru_cache(maxsize=4)
def _conditions(contestants: tuple[tuple[str, str, tuple[tuple[str, float], ...]], ...]) -> dict:
    from rig.sim.sweep import condition_sweep
    return condition_sweep({label: (law, dict(g)) for label, law, g in contestants})


def conditions(r: Mapping[str, CaseResult]) -> Sweeps:
    """The condition sweeps (``rig.sim.sweep.CONDITIONS``, test 2 for 4 s) of the laws in :data:`CONTESTANTS`,
    with the gains the results ran with (cached per gains)."""
    return _conditions(tuple((v, r[f"{v} test1"].case.law, tuple(sorted(r[f"{v} test1"].case.gains.items())))
                             for v in CONTESTANTS))


def ratios(sweeps: Sweeps, condition: str) -> list[float]:
    """PI's IMSE over BC-TD's at each grid value of ``condition`` (>1: BC-TD better)."""
    pi, bc = (sweeps[condition][v] for v in CONTESTANTS)
    return [p["IMSE"] / b["IMSE"] for p, b in zip(pi, bc)]


def _at(condition: str, value: float) -> int:
    from rig.sim.sweep import CONDITIONS
    return CONDITIONS[condition][1].index(value)


TD_BANDWIDTHS = (10.0, 100.0, 300.0, 1000.0)  # rad/s, beside the tuned wt (Result 1)
TD_NOISE_UM = (0.0, 10.0)


@lru_cache(maxsize=4)
def _td_sweep(gains: tuple[tuple[str, float], ...]) -> dict[float, list[dict[str, float]]]:
    from rig.sim.sweep import condition_run
    g = dict(gains)
    wts = sorted({*TD_BANDWIDTHS, g["wt"]})
    return {n: [{"wt": wt, **condition_run("bc-td", {**g, "wt": wt}, "noise", n)} for wt in wts] for n in TD_NOISE_UM}


def td_sweep(r: Mapping[str, CaseResult]) -> dict[float, list[dict[str, float]]]:
    """Result 1: tuned BC-TD on test 2 (4 s) with its TD bandwidth wt varied, per LVDT noise (um)."""
    return _td_sweep(tuple(sorted(r["bc-td tuned test1"].case.gains.items())))


def td_checks(td: Mapping[float, list[Mapping[str, float]]], tuned_wt: float) -> dict[str, bool]:
    def rises(rows: list) -> bool:
        up = [x["IMSE"] for x in rows if x["wt"] >= tuned_wt]
        return all(b > a for a, b in zip(up, up[1:])) and up[-1] > 10 * up[0]
    return {"Result 1: a larger TD bandwidth worsens tracking (IMSE rises with wt above the tuned one, "
            "x10 or more at 1000 rad/s), with LVDT noise": rises(td[max(TD_NOISE_UM)]),
            "Result 1 through the noise: the rise is x3 or more smaller without LVDT noise":
                td[0.0][-1]["IMSE"] / td[0.0][0]["IMSE"] * 3 < td[max(TD_NOISE_UM)][-1]["IMSE"] / td[max(TD_NOISE_UM)][0]["IMSE"]}


def td_table(td: Mapping[float, list[Mapping[str, float]]]) -> str:
    rows = [[f"{x['wt']:.4g}", *[td[n][i]["IMSE"] for n in TD_NOISE_UM], td[max(TD_NOISE_UM)][i]["IMSC_SpoolCmd"]]
            for i, x in enumerate(td[0.0])]
    return "\n".join(["Result 1: tuned BC-TD, test 2 (4 s), TD bandwidth wt varied",
                       format_table(["wt (rad/s)", *[f"IMSE, noise {n:g} um" for n in TD_NOISE_UM],
                                     f"IMSC, noise {max(TD_NOISE_UM):g} um (V^2)"], rows),
                       "Finding (Result 1): the IMSE rises with wt alike with and without LVDT noise, so a "
                       "faster TD worsens tracking here through the loop itself (the valve effort IMSC "
                       "rises with it), not through the noise it passes."])


def condition_checks(sweeps: Sweeps) -> dict[str, bool]:
    """Where BC-TD's advantage over PI (tuned alike) appears or grows, as checks that can fail."""
    fr, noise, spread, rate = (ratios(sweeps, c) for c in ("friction", "noise", "spread", "rate"))
    at20 = _at("friction", RIG_FRICTION)
    return {
        "conditions: BC-TD's advantage grows with seal friction (each step from 20 N up, x1.1 or more at 80 N)":
            all(b >= a for a, b in zip(fr[at20:], fr[at20 + 1:])) and fr[-1] > 1.1 * fr[at20],
        "conditions: LVDT noise grows BC-TD's advantage (40 um: x1.1 or more over no noise)":
            noise[-1] > 1.1 * noise[_at("noise", 0.0)],
        "conditions: BC-TD keeps its advantage under +-20 % parameter spread": spread[_at("spread", 0.2)] > 1.0,
        "conditions: the advantage needs the fast loop (at 250 Hz below 0.9 x its 1 kHz value)":
            rate[_at("rate", 250.0)] < 0.9 * rate[_at("rate", 1000.0)],
    }


def checks_of(i: Indices, sweeps: Sweeps, td: Mapping[float, list[Mapping[str, float]]],
              tuned_wt: float, stages: Stages) -> dict[str, bool]:
    """The paper's claims as tests that a result can fail (module docstring)."""
    tuned = "pi tuned" in {k.rsplit(" ", 1)[0] for k in i} and "bc-td tuned" in {k.rsplit(" ", 1)[0] for k in i}
    a, b = ("bc-td tuned", "pi tuned") if tuned else ("bc-td grid", "pi paper")
    spread = tuple(f"spread{s}" for s in SPREAD_SEEDS)
    return {
        "paper's gains: BC-TD beats PI on IAPE and IMSE in tests 1 and 2": beats(i, "bc-td paper", "pi paper", TESTS[:2]),
        "tuned alike: BC-TD beats PI on IAPE and IMSE in tests 1 and 2": beats(i, a, b, TESTS[:2]),
        "tuned alike: BC-TD's advantage larger in test 2 than in test 1":
            advantage(i, a, b, "test2") > max(1.0, advantage(i, a, b, "test1")),
        "tuned alike: BC-TD's IMSE lower than PI's on the square wave (test 3)": advantage(i, a, b, "test3") > 1.0,
        "tuned alike: BC-TD beats PI under +-20 % parameter spread": beats(i, a, b, spread),
        remark7("paper's gains"): imsc_not_larger(i, "bc-td paper", "pi paper", TESTS),
        remark7("tuned alike"): imsc_not_larger(i, a, b, TESTS),
        remark8("paper's gains"): upper_worse(stages, "bc-td paper") and upper_worse(stages, "pi paper"),
        remark8("tuned alike"): upper_worse(stages, a) and upper_worse(stages, b),
        "tuned alike: BC-TD beats PI with a 50 N load": beats(i, a, b, ("load",)),
        "noise: the LVDT noise adds x3 more IMSE to BC than to BC-TD":
            noise_sensitivity(i, "bc") > 3.0 * max(noise_sensitivity(i, "bc-td"), 0.0)
            and noise_sensitivity(i, "bc") > 0.0,
        **condition_checks(sweeps),
        **td_checks(td, tuned_wt),
    }


def checks(r: dict[str, CaseResult]) -> dict[str, bool]:
    return checks_of({k: v.indices for k, v in r.items()}, conditions(r), td_sweep(r),
                     r["bc-td tuned test1"].case.gains["wt"], stages_of(r))


def stages_of(r: Mapping[str, CaseResult]) -> dict[str, dict[str, float]]:
    """Variant -> :func:`stage_errors` of its test 3 run, from the error the controller saw (the frames)."""
    return {k.rsplit(" ", 1)[0]: stage_errors(c.run.t, c.run.monitor["r"], c.run.monitor["e"])
            for k, c in r.items() if k.endswith(" test3")}


FINDINGS = {  # what this model says about each claim (the tests hold reproduce to it)
    "paper's gains: BC-TD beats PI on IAPE and IMSE in tests 1 and 2": False,
    "tuned alike: BC-TD beats PI on IAPE and IMSE in tests 1 and 2": True,
    "tuned alike: BC-TD's advantage larger in test 2 than in test 1": False,
    "tuned alike: BC-TD's IMSE lower than PI's on the square wave (test 3)": True,
    "tuned alike: BC-TD beats PI under +-20 % parameter spread": False,
    "tuned alike: BC-TD beats PI with a 50 N load": False,
    "noise: the LVDT noise adds x3 more IMSE to BC than to BC-TD": False,
    "conditions: BC-TD's advantage grows with seal friction (each step from 20 N up, x1.1 or more at 80 N)": True,
    "conditions: LVDT noise grows BC-TD's advantage (40 um: x1.1 or more over no noise)": False,
    "conditions: BC-TD keeps its advantage under +-20 % parameter spread": False,
    "conditions: the advantage needs the fast loop (at 250 Hz below 0.9 x its 1 kHz value)": True,
    "Result 1: a larger TD bandwidth worsens tracking (IMSE rises with wt above the tuned one, "
    "x10 or more at 1000 rad/s), with LVDT noise": True,
    "Result 1 through the noise: the rise is x3 or more smaller without LVDT noise": False,
    remark7("paper's gains"): True,  # BC-TD's paper gains spend less by not tracking (mm errors)
    remark7("tuned alike"): True,
    remark8("paper's gains"): False,  # PI's lower stages are the worse; test 3 has no gravity load
    remark8("tuned alike"): False,
}


def _gains_text(g: Mapping[str, float]) -> str:
    return ", ".join(f"{k} {v:.3g}" for k, v in g.items()) or "defaults"


def step_table(r: dict[str, CaseResult], labels: list[str]) -> list[list[object]]:
    """Test 3's three 10 mm edges after the skip, per variant: mean rise, overshoot, settling, ss error."""
    rows = []
    for v in labels:
        res = r[f"{v} test3"].run
        y, ref = res.truth["xp"], res.monitor["r"]
        ms = []
        for n in (1, 2, 3):
            t0 = n * EDGE_PERIOD
            k = int(np.searchsorted(res.t, t0))
            ms.append(step_metrics(res.t, y, t0, t0 + EDGE_PERIOD, float(ref[k - 1]), float(ref[k])))
        mean = {key: float(np.mean([m[key] for m in ms])) for key in ms[0]}
        rows.append([v, mean["rise"] * 1e3, mean["overshoot"], mean["settling"] * 1e3, mean["steady_error"] * 1e6])
    return rows


def table(r: dict[str, CaseResult]) -> str:
    labels = [v for v in dict.fromkeys(k.rsplit(" ", 1)[0] for k in r) if f"{v} test1" in r]
    gains = {v: r[f"{v} test1"].case.gains for v in labels}
    cols = list(TESTS) + ["sim", "spread", "load"]

    def value(v: str, task: str, key: str) -> float:
        if task == "spread":  # the worse of the two spread plants
            return max(r[f"{v} spread{s}"].indices[key] for s in SPREAD_SEEDS)
        return r[f"{v} {task}"].indices[key]

    out = ["Servo valve, Table 4 and held-out tasks, through the frames (after 1 s; spread: the worse "
           "of two +-20 % plants; load: test 2 with 50 N)"]
    for key, unit, pk in (("IAPE", "m", (0, 1)), ("IMSE", "m^2", (2, 3)), ("IMSC_SpoolCmd", "V^2", (4, 5))):
        rows = [[v, _gains_text(gains[v]) if v != "bc-td grid" else "k1 400, k2 200, k3 300, wt 100, w_vel 500",
                 *[value(v, t, key) for t in cols]] for v in labels]
        rows += [[f"paper Table 4 {law}", "", *[PAPER[t][pk[j]] for t in TESTS], float("nan"), float("nan"),
                  float("nan")] for j, law in enumerate(("BC-TD", "PI"))]
        out += ["", f"{key.split('_')[0]} ({unit})", format_table(["law, gains", "gains", *cols], rows)]
    out += ["", "Step response, test 3's 10 mm edges (mean of three; true position)",
            format_table(["law, gains", "rise 10-90 % (ms)", "overshoot (%)", "settling 2 % (ms)",
                          "ss error (um)"], step_table(r, labels))]
    st = stages_of(r)
    out += ["", f"Remark 8, test 3's steady error: mean |e| through the frames over the last "
            f"{STEADY_PART:.0%} of each constant stage (um; position step {position_step() * 1e6:g} um)",
            format_table(["law, gains", "upper stages", "lower stages", "upper / lower"],
                         [[v, st[v]["upper"] * 1e6, st[v]["lower"] * 1e6,
                           st[v]["upper"] / st[v]["lower"] if st[v]["lower"] > 0 else float("nan")]
                          for v in labels])]
    i = {k: v.indices for k, v in r.items()}
    if "bc noise" in r:
        out += ["", "Fig. 4, simulation reference 40 + 20 sin(4 pi t) mm: LVDT noise (1e-5 m) vs quantisation only",
                format_table(["law (grid gains)", "IMSE noise", "IMSE quantisation only", "added by noise"],
                             [["BC-TD", i["bc-td grid sim"]["IMSE"], i["bc-td clean"]["IMSE"],
                               noise_sensitivity(i, "bc-td")],
                              ["BC", i["bc noise"]["IMSE"], i["bc clean"]["IMSE"], noise_sensitivity(i, "bc")]])]
    if all(f"{v} test1" in r for v in CONTESTANTS):
        out += ["", conditions_table(conditions(r)), "", td_table(td_sweep(r))]
    return "\n".join(out)


def conditions_table(sweeps: Sweeps) -> str:
    """Per condition: each grid value, both laws' IMSE and PI / BC-TD; then the finding it names."""
    from rig.sim.sweep import CONDITIONS
    out = ["Conditions (test 2, 4 s, one condition varied from the rig's: 20 N friction, no noise, 141 Hz "
           "valve, nominal plant, 1 kHz): IMSE (m^2) of the laws tuned alike"]
    for cond, (what, grid) in CONDITIONS.items():
        rows = [[f"{v:g}", *[sweeps[cond][c][n]["IMSE"] for c in CONTESTANTS], q]
                for n, (v, q) in enumerate(zip(grid, ratios(sweeps, cond)))]
        out += ["", format_table([what, *CONTESTANTS, "PI / BC-TD"], rows)]
    fr, sp, rt, nz = (ratios(sweeps, c) for c in ("friction", "spread", "rate", "noise"))
    ok = list(condition_checks(sweeps).values())
    out += ["", f"Finding: BC-TD's advantage over the tuned PI {'grows' if ok[0] else 'does not grow'} with seal "
            f"friction, x{fr[_at('friction', RIG_FRICTION)]:.2f} at the rig's {RIG_FRICTION:g} N to x{fr[-1]:.2f} "
            "at 80 N.  Reason (inferred, not isolated by a run): friction is a force step at every velocity "
            "reversal; BC-TD feeds back the velocity (TD) and the pressures, so it opposes the step as the "
            "piston decelerates, where PI must first build a position error.  "
            f"It {'needs' if ok[3] else 'does not need'} the 1 kHz loop (x{rt[_at('rate', 1000.0)]:.2f} at 1 kHz, "
            f"x{rt[_at('rate', 250.0)]:.2f} at 250 Hz) and {'survives' if ok[2] else 'needs'} the nominal model "
            f"(x{sp[_at('spread', 0.2)]:.2f} under +-20 % spread); LVDT noise {'grows' if ok[1] else 'does not grow'} "
            f"it (x{nz[_at('noise', 0.0)]:.2f} without, x{nz[-1]:.2f} at 40 um).  The paper's rig, a 1 kHz board "
            "with real seals on a cylinder it identified, sits where the advantage is."]
    return "\n".join(out)


def conditions_plots(sweeps: Sweeps, out: Path) -> list[Path]:
    from rig.sim.sweep import CONDITIONS
    paths = []
    for cond, (what, grid) in CONDITIONS.items():
        fig, axes = figure(1, 2)
        for c in CONTESTANTS:
            axes[0][0].semilogy(grid, [x["IMSE"] for x in sweeps[cond][c]], "o-", label=c)
        axes[0][0].set_ylabel("IMSE test 2 (m^2)")
        axes[0][0].legend(fontsize=7)
        axes[0][1].plot(grid, ratios(sweeps, cond), "o-k")
        axes[0][1].axhline(1.0, color="0.6", lw=0.8)
        axes[0][1].set_ylabel("PI / BC-TD IMSE (>1: BC-TD better)")
        for ax in axes[0]:
            ax.set_xlabel(what)
        paths.append(save(fig, out / f"reproduce-hydraulic-conditions-{cond}.png"))
    return paths


def plots(r: dict[str, CaseResult], out: Path) -> list[Path]:
    shown = [v for v in ("pi paper", "pi tuned", "bc-td grid", "bc-td tuned") if f"{v} test1" in r]
    fig, axes = figure(3, 2)
    for row, t in enumerate(TESTS):
        for n, v in enumerate(shown):
            res = r[f"{v} {t}"].run
            if n == 0:
                axes[row][0].plot(res.t, res.monitor["r"] * 1e3, "k:", lw=1, label="reference")
            axes[row][0].plot(res.t, res.truth["xp"] * 1e3, lw=0.9, label=v)
            axes[row][1].plot(res.t, (res.truth["xp"] - res.monitor["r"]) * 1e3, lw=0.8, label=v)
        axes[row][0].set_ylabel(f"{t}: position (mm)")
        axes[row][1].set_ylabel("true error (mm)")
        axes[row][1].set_ylim(-2, 2)
        axes[row][0].legend(fontsize=6)
        axes[row][1].legend(fontsize=6)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    paths = [save(fig, out / "reproduce-hydraulic-table4.png")]
    if "bc noise" in r:
        fig, axes = figure(1, 2)
        for label, name in (("bc-td grid sim", "BC-TD"), ("bc noise", "BC")):
            res = r[label].run
            axes[0][0].plot(res.t, res.monitor["e"] * 1e3, lw=0.8, label=name)
            axes[0][1].plot(res.t, res.commands["SpoolCmd"] * 10, lw=0.6, label=name)
        axes[0][0].set_ylabel("tracking error (mm)")
        axes[0][1].set_ylabel("valve command (V)")
        for ax in axes[0]:
            ax.set_xlabel("t (s)")
            ax.legend(fontsize=7)
        paths.append(save(fig, out / "reproduce-hydraulic-fig4.png"))
    if all(f"{v} test1" in r for v in CONTESTANTS):
        paths += conditions_plots(conditions(r), out)
    return paths
