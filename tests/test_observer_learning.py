"""The gyroscope's neural observer as an option that learns f_m (controllers/gyro/observer.py LEARNING)."""

from __future__ import annotations

import numpy as np

from controllers.gyro.observer import LEARNING, ObserverGains, RbfObserver
from rig.sim.reproduce import CaseResult, Case, run_case
from rig.sim.reproduce.gyro import WIDE_PHI, explained_over_time


def test_the_paper_settings_stay_the_default():
    g = ObserverGains()
    assert (g.nodes, g.centre, g.width, g.f, g.grid, g.kappa) == (40, 0.1, 0.3, 0.01, 0, 0.0)


def test_torus_centres_cover_the_references_range():
    obs = RbfObserver(ObserverGains(**LEARNING), 1e-3)
    w = obs.weights
    assert w.shape == (LEARNING["grid"] ** 2, 2) and not w.any()
    c = obs._grid
    region = np.array(ObserverGains().region)
    assert np.allclose(np.abs(c).max(axis=0), region, rtol=0.05)  # every state reaches its amplitude
    assert np.allclose(((c / region)[:, :2] ** 2 + (c / region)[:, 2:] ** 2), 1.0)  # on the torus


def test_the_network_sits_near_every_reference_state():
    # the paper's single centre: the Gaussian on the trajectory is ~1e-5; on the torus one node is near
    obs_paper, obs_grid = RbfObserver(ObserverGains(), 1e-3), RbfObserver(ObserverGains(**LEARNING), 1e-3)
    for tau in np.linspace(0.0, 20.0, 41):
        x = [np.sin(4.17 * tau), 1.2 * np.sin(5.11 * tau), 4.17 * np.cos(4.17 * tau), 6.132 * np.cos(5.11 * tau)]
        for o in (obs_paper, obs_grid):
            o.xhat = list(x)
            o.correct((x[0], x[1]))
        assert max(obs_grid._sigma_g) > 0.5
    assert obs_paper._sigma < 1e-3


def _run(label: str, gains: dict, duration: float) -> CaseResult:
    return run_case("gyro", Case(label, "rbf-bs", "sine", duration=duration, gains=gains))


def test_the_learning_network_explains_f_m_within_10_tau():
    # 10 tau through the frames (~10,000 ticks); by tau 5-10 the wide-layer network explains most of f_m
    t, ev = explained_over_time(_run("smooth", {**LEARNING, "phi": WIDE_PHI}, 10.0))
    assert ev[-1] > 0.6, (t, ev)

