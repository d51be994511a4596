"""Each gyroscope and electrostatic claim check fails on a crafted result that contradicts it."""

from __future__ import annotations

import numpy as np

from rig.sim.reproduce import electrostatic as es
from rig.sim.reproduce import gyro


def _gyro_ok():
    """RMS (% amp), observer error, f_m explained, drive change per tick, |corr(f^, d)|: every claim holds."""
    rms = {"rbf-bs sine": {"x": 0.3, "y": 0.5}, "rbf-bs random": {"x": 0.6, "y": 0.9},
           "pd sine": {"x": 2.3, "y": 2.5}, "pd random": {"x": 2.4, "y": 4.0}}
    for sc in ("sine", "random"):
        rms[f"rbf-learn {sc}"] = {a: 0.5 * v for a, v in rms[f"rbf-bs {sc}"].items()}
        rms[f"rbf-smooth {sc}"] = dict(rms[f"rbf-bs {sc}"])
        rms[f"rbf-wide {sc}"] = {a: 3 * v for a, v in rms[f"rbf-bs {sc}"].items()}
    ev = {"rbf-bs sine": 0.0, "rbf-bs random": 0.0, "rbf-learn sine": 0.45, "rbf-learn random": 0.45,
          "rbf-smooth sine": 0.9, "rbf-smooth random": 0.95, "rbf-fast sine": 0.57, "rbf-fast-nosm sine": -6.8}
    du = {"rbf-bs sine": 34.0, "rbf-bs random": 34.0, "rbf-learn sine": 34.0, "rbf-learn random": 34.0,
          "rbf-smooth sine": 3.0, "rbf-smooth random": 3.0, "pd sine": 1.7, "pd random": 1.7}
    dcorr = {"rbf-learn sine": 0.4, "rbf-smooth sine": 0.3, "rbf-learn random": 0.01, "rbf-smooth random": 0.01}
    return rms, {"rbf-bs sine": 2e-4, "rbf-bs random": 2e-4}, ev, du, dcorr


def _gyro_claim(start: str) -> str:
    return next(c for c in gyro.FINDINGS if c.startswith(start))


def test_gyro_claims_hold_then_fail_one_by_one():
    rms, obs, ev, du, dc = _gyro_ok()
    assert all(gyro.checks_of(rms, obs, ev, du, dc).values())
    assert set(gyro.checks_of(rms, obs, ev, du, dc)) == set(gyro.FINDINGS)

    def fails(start: str, rms=rms, obs=obs, ev=ev, du=du, dc=dc) -> None:
        claim = _gyro_claim(start)
        assert not gyro.checks_of(rms, obs, ev, du, dc)[claim], claim

    def with_rms(label: str, axis: str, value: float) -> dict:
        out = {k: dict(v) for k, v in rms.items()}
        out[label][axis] = value
        return out

    fails("rbf-bs: RMS error < 1 %", rms=with_rms("rbf-bs sine", "y", 1.2))  # the old 2 % threshold passed this
    fails("rbf-bs: RMS error at most a quarter", rms=with_rms("pd sine", "x", 0.9))
    fails("observer position error bounded", obs={**obs, "rbf-bs random": 2e-3})
    # what the rig measures: no difference between the disturbances
    fails("random disturbance: larger error", rms={**rms, "rbf-bs random": dict(rms["rbf-bs sine"])})
    fails("paper's observer: the network explains under 5 %", ev={**ev, "rbf-bs sine": 0.5})  # a network that works
    fails("learning observer: the network explains", ev={**ev, "rbf-smooth random": 0.6})
    fails("learning observer: the network explains", ev={**ev, "rbf-learn sine": 0.0})       # the paper's
    fails("learning observer: tracking RMS below", rms=with_rms("rbf-learn random", "y", 0.9))
    fails("learning observer, 5x wider layer", du={**du, "rbf-smooth sine": 20.0})
    fails("learning observer, 5x wider layer", rms=with_rms("rbf-smooth sine", "x", 0.4))
    fails("the wider layer needs the learning network", rms=with_rms("rbf-wide sine", "x", 0.5))
    fails("random d(t), white per tick", dc={**dc, "rbf-smooth random": 0.5})
    fails("sine d(t), slower than the adaptation", dc={**dc, "rbf-learn sine": 0.05})
    fails("sigma-modification keeps F = 1e7", ev={**ev, "rbf-fast-nosm sine": 0.5})    # no drift to show
    fails("sigma-modification keeps F = 1e7", ev={**ev, "rbf-fast sine": -1.0})       # drifts with it too
    fails("smooth control force", du={**du, "pd sine": 1.0})


def _es_ok():
    labels = [f"{law} {sc}" for sc in es.SETPOINTS + es.NOISE for law in ("blf-fs", "blf-of")]
    grid = {"blf-of": np.full((2, 2), 0.19), "quad-of": np.array([[0.0, 0.0], [0.0, 0.19]])}
    return ({k: 0.19 for k in labels}, {k: 1e-4 for k in labels}, {k: True for k in labels}, grid)


def test_electrostatic_claims_hold_then_fail_one_by_one():
    margins, final, inside, grid = _es_ok()
    out = es.checks_of(margins, final, inside, grid)
    assert all(out.values()) and set(out) == set(es.FINDINGS)
    claims = list(out)
    assert not es.checks_of({**margins, "blf-of sp1.7": 0.0}, final, inside, grid)[claims[0]]
    assert not es.checks_of(margins, {**final, "blf-fs sp0.3": 1e-2}, inside, grid)[claims[1]]
    assert not es.checks_of(margins, final, {**inside, "blf-of noise0.01": False}, grid)[claims[2]]
    worse = {"blf-of": np.array([[0.19, 0.0], [0.19, 0.19]]), "quad-of": np.full((2, 2), 0.19)}
    assert not es.checks_of(margins, final, inside, worse)[claims[3]]
    # a knife edge: the contrast in one cell only (the old sp1.7-load point) is not a region
    edge = {"blf-of": np.full((2, 2), 0.19), "quad-of": np.array([[0.19, 0.0], [0.19, 0.19]])}
    assert not es.checks_of(margins, final, inside, edge)[claims[4]]
