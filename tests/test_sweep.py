"""rig sweep: the measured Bode of PI on the servo valve against the linearised model."""

from __future__ import annotations

import numpy as np

from rig.sim.sweep import Decimated, frequency_response, linearised_response

FREQS = (0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0)


def test_bode_of_pi_on_the_servo_valve_matches_the_linearised_model_within_1_db():
    # the paper's PI (90, 10) on the frictionless plant (Coulomb friction has no linearisation)
    model = linearised_response(np.linspace(0.2, 10, 200), 90.0, 10.0)
    bw = model.bandwidth()
    assert 3.0 < bw < 8.0  # the loop's crossover: kp * flow gain ~ 24 rad/s
    freqs = [f for f in FREQS if f <= bw]
    measured = frequency_response("hydraulic", "pi", freqs, gains={"kp": 90.0, "ki": 10.0})
    lin = linearised_response(freqs, 90.0, 10.0)
    assert np.all(np.abs(measured.magnitude_db - lin.magnitude_db) < 1.0), (measured, lin)
    assert np.all(np.abs(measured.phase_deg - lin.phase_deg) < 5.0)


def test_the_check_would_see_a_wrong_model():
    """A model with a flow gain 30 % off misses the measurement by more than 1 dB near the bandwidth."""
    right = linearised_response([4.0], 90.0, 10.0)
    wrong = linearised_response([4.0], 90.0 * 0.7, 10.0)  # same as a 30 % lower flow gain
    assert abs(right.magnitude_db[0] - wrong.magnitude_db[0]) > 1.0


def test_decimated_controller_runs_the_law_every_nth_frame():
    calls = []

    class Law:
        def step(self, sensors, k):
            calls.append(k)
            return {"u": float(k)}

        def reset(self):
            pass

        def monitor(self):
            return {}

    d = Decimated(Law(), 4)
    out = [d.step({}, k)["u"] for k in range(1, 10)]
    assert calls == [1, 4, 8] and out == [1, 1, 1, 4, 4, 4, 4, 8, 8]


def test_cli_refuses_other_devices_and_a_gains_file_of_another_law(capsys):
    from pathlib import Path

    from rig.cli.main import main

    assert main(["sweep", "gyro"]) == 2
    assert "servo valve board only" in capsys.readouterr().err
    pi_file = Path(__file__).parents[1] / "rig/sim/reproduce/gains/hydraulic-pi.toml"
    assert main(["sweep", "hydraulic", "--controller", "bc-td", "--gains", str(pi_file), "--freqs", "1"]) == 2
    assert "is for hydraulic pi, not hydraulic bc-td" in capsys.readouterr().err
