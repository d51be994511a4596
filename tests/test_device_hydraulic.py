"""The servo valve board without its bus: options, sensors, noise, limit faults, fail-safe."""

from __future__ import annotations

import statistics
from dataclasses import asdict

import pytest

from firmware_sim.hydraulic.board import FAULT_END_STOP, FAULT_OVER_PRESSURE, Device, DeviceOptions
from firmware_sim.hydraulic.params import BETA_SIM, NOMINAL
from rig.errors import ConfigError, FrameError


def run(dev: Device, u: float, ticks: int) -> list[dict[str, float]]:
    out = []
    for _ in range(ticks):
        dev.apply({"SpoolCmd": u})
        dev.step()
        out.append(dev.sense())
    return out


def test_contract_attributes() -> None:
    dev = Device()
    assert dev.name == "hydraulic" and dev.dt == 1e-3
    assert set(dev.sense()) == {"Position", "P1", "P2"}
    assert {"xp", "vp", "P1", "P2", "xv", "xvd"} <= set(dev.truth())


@pytest.mark.parametrize("options", [DeviceOptions(), DeviceOptions(beta=BETA_SIM, noise=True, spread=0.1,
                                                                  disturbance="sine", x0=0.04)])
def test_options_round_trip_through_a_mapping(options: DeviceOptions) -> None:
    assert DeviceOptions.from_mapping(asdict(options)) == options


@pytest.mark.parametrize("mapping, word", [({"nosie": True}, "nosie"), ({"disturbance": "gust"}, "gust"),
                                           ({"spread": 1.2}, "spread"), ({"beta": -1.0}, "beta"),
                                           ({"overpressure_fraction": 0.0}, "overpressure_fraction")])
def test_bad_options_raise_config_error_naming_them(mapping: dict, word: str) -> None:
    with pytest.raises(ConfigError, match=word):
        DeviceOptions.from_mapping(mapping)


def test_options_select_the_plant() -> None:
    assert Device().params.beta == NOMINAL.beta == 1.5e8
    dev = Device(options=DeviceOptions(beta=BETA_SIM, friction=20.0, load=30.0))
    assert (dev.params.beta, dev.params.Fc, dev.params.F_load) == (BETA_SIM, 20.0, 30.0)
    a, b = Device(seed=1, options=DeviceOptions(spread=0.2)), Device(seed=2, options=DeviceOptions(spread=0.2))
    assert a.params != NOMINAL and a.params != b.params
    assert a.params == Device(seed=1, options=DeviceOptions(spread=0.2)).params


def test_sensors_without_noise_are_the_truth() -> None:
    dev = Device(options=DeviceOptions(x0=0.03))
    for s in run(dev, 0.2, 100):
        pass
    t = dev.truth()
    assert s == {"Position": t["xp"], "P1": t["P1"], "P2": t["P2"]}
    assert t["xp"] > 0.03


def test_noise_is_seeded_and_of_the_stated_level() -> None:
    opts = DeviceOptions(noise=True, noise_std=2e-5)
    a = [s["Position"] for s in run(Device(seed=5, options=opts), 0.0, 4000)]
    b = [s["Position"] for s in run(Device(seed=5, options=opts), 0.0, 4000)]
    c = [s["Position"] for s in run(Device(seed=6, options=opts), 0.0, 4000)]
    assert a == b and a != c
    # 4000 samples: the sample std is within 5 % of the true one with overwhelming probability
    assert statistics.stdev(a) == pytest.approx(2e-5, rel=0.05)
    assert statistics.mean(a) == pytest.approx(0.055, abs=3e-6)


def test_reset_replays_the_same_run() -> None:
    dev = Device(seed=3, options=DeviceOptions(noise=True, pressure_noise_std=500.0))
    first = run(dev, 0.1, 200)
    dev.reset()
    assert run(dev, 0.1, 200) == first


@pytest.mark.parametrize("u, side", [(1.0, "top"), (-1.0, "bottom")])
def test_end_stop_fault_and_sensor_range(u: float, side: str) -> None:
    dev = Device()
    assert dev.limit_faults() == set()
    sensed = run(dev, u, 600)
    assert FAULT_END_STOP in dev.limit_faults()
    assert sensed[-1]["Position"] == (NOMINAL.L if side == "top" else 0.0)
    # leaving the stop clears the (not latched) fault
    run(dev, -u, 40)
    assert FAULT_END_STOP not in dev.limit_faults()


def test_over_pressure_fault_at_the_threshold() -> None:
    """Pushing into the stop drives the cap side to supply: the fault appears at 0.995 Ps."""
    dev = Device()
    seen_at = None
    for k in range(1500):
        dev.apply({"SpoolCmd": 1.0})
        dev.step()
        if FAULT_OVER_PRESSURE in dev.limit_faults():
            seen_at = dev.truth()["P1"]
            break
    assert seen_at is not None and 0.995 * NOMINAL.Ps <= seen_at <= NOMINAL.Ps
    low = Device(options=DeviceOptions(overpressure_fraction=0.5))
    run(low, 0.5, 300)
    assert FAULT_OVER_PRESSURE in low.limit_faults()


def test_fail_safe_centres_the_spool_and_stops_the_piston() -> None:
    """After the oil column's ringing (~0.3 s at b = 30 N s/m) the centred valve holds the piston."""
    dev = Device()
    run(dev, 0.5, 50)
    dev.fail_safe()
    for _ in range(400):
        dev.step()
    x_then = dev.truth()["xp"]
    for _ in range(200):
        dev.step()
    t = dev.truth()
    assert t["u"] == 0.0 and abs(t["xv"]) < 1e-6 and abs(t["vp"]) < 1e-4
    assert abs(t["xp"] - x_then) < 2e-6


@pytest.mark.parametrize("u, held", [(2.0, 1.0), (-3.0, -1.0), (0.25, 0.25)])
def test_apply_saturates_at_the_valve(u: float, held: float) -> None:
    dev = Device()
    dev.apply({"SpoolCmd": u, "Enable": 1})
    assert dev.truth()["u"] == held


@pytest.mark.parametrize("command", [{}, {"Spool": 0.1}, {"SpoolCmd": float("nan")}])
def test_apply_rejects_a_bad_command(command: dict) -> None:
    with pytest.raises(FrameError, match="SpoolCmd"):
        Device().apply(command)


@pytest.mark.parametrize("kind", ["sine", "step"])
def test_disturbance_force_moves_a_centred_piston(kind: str) -> None:
    opts = DeviceOptions(disturbance=kind, disturbance_amplitude=200.0, disturbance_freq=2.0)
    dev = Device(options=opts)
    moved = max(abs(s["Position"] - 0.055) for s in run(dev, 0.0, 300))
    assert moved > 1e-6
    assert max(abs(s["Position"] - 0.055) for s in run(Device(), 0.0, 300)) < 1e-9
