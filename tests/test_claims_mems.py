"""Each gyroscope and electrostatic claim check fails on a crafted result that contradicts it."""

from __future__ import annotations

import numpy as np

from rig.reproduce import electrostatic as es
from rig.reproduce import gyro


def _gyro_ok():
    rms = {"rbf-bs sine": {"x": 0.3, "y": 0.5}, "rbf-bs random": {"x": 0.6, "y": 0.9},
           "pd sine": {"x": 2.3, "y": 2.5}, "pd random": {"x": 2.4, "y": 4.0}}
    return rms, {"rbf-bs sine": 2e-4, "rbf-bs random": 2e-4}


def test_gyro_claims_hold_then_fail_one_by_one():
    rms, obs = _gyro_ok()
    assert all(gyro.checks_of(rms, obs).values()) and set(gyro.checks_of(rms, obs)) == set(gyro.FINDINGS)
    bad = {k: dict(v) for k, v in rms.items()}
    bad["rbf-bs sine"]["y"] = 1.2  # the old 2 % threshold passed this
    assert not gyro.checks_of(bad, obs)["rbf-bs: RMS error < 1 % of amplitude on both axes, both disturbances"]
    bad = {k: dict(v) for k, v in rms.items()}
    bad["pd sine"]["x"] = 0.9
    assert not gyro.checks_of(bad, obs)["rbf-bs: RMS error at most a quarter of PD's, both axes, both disturbances"]
    assert not gyro.checks_of(rms, {**obs, "rbf-bs random": 2e-3})["observer position error bounded (< 1e-3)"]
    same = {**rms, "rbf-bs random": dict(rms["rbf-bs sine"])}  # what the rig measures: no difference
    assert not gyro.checks_of(same, obs)[
        "random disturbance: larger error than the sinusoidal one (the paper), by 10 % or more"]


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
