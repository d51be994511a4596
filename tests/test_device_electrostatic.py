"""Electrostatic device: options, sensing, noise, faults, fail-safe."""

from __future__ import annotations

import pytest

from firmware_sim.electrostatic.board import Device, DeviceOptions
from firmware_sim.electrostatic.params import NOMINAL
from rig.errors import ConfigError


def test_from_mapping_round_trip_and_unknown_key() -> None:
    opt = DeviceOptions.from_mapping({"noise": True, "noise_level": 0.01, "sense_velocity": False})
    assert opt == DeviceOptions(noise=True, noise_level=0.01, sense_velocity=False)
    with pytest.raises(ConfigError, match="noise_levle"):
        DeviceOptions.from_mapping({"noise_levle": 0.01})


@pytest.mark.parametrize("bad", [{"disturbance": "gust"}, {"spread": -0.1}, {"spread": 1.0}, {"noise_level": float("nan")}])
def test_bad_option_values(bad: dict) -> None:
    with pytest.raises(ConfigError, match=next(iter(bad))):
        DeviceOptions.from_mapping(bad)


def test_device_dt_is_model_time_per_tick() -> None:
    assert Device().dt == 1e-2 == NOMINAL.dtau


@pytest.mark.parametrize("sense_velocity", [True, False])
def test_velocity_only_in_full_state_configuration(sense_velocity: bool) -> None:
    dev = Device(options=DeviceOptions(sense_velocity=sense_velocity))
    dev.apply({"Va": 2.0, "Vb": 0.0})
    for _ in range(50):
        dev.step()
    t, s = dev.truth(), dev.sense()
    assert s["Gap"] == pytest.approx(t["x"])
    assert t["v"] < 0.0  # pulled toward the top electrode
    assert s["Velocity"] == (pytest.approx(t["v"]) if sense_velocity else 0.0)


@pytest.mark.parametrize("n", [0.005, 0.01])
def test_noise_is_seeded_uniform_on_x1(n: float) -> None:
    def samples(seed: int) -> list[float]:
        dev = Device(seed=seed, options=DeviceOptions(noise=True, noise_level=n))
        return [dev.sense()["Gap"] / NOMINAL.g0 - 1.0 for _ in range(2000)]

    a, b, c = samples(1), samples(1), samples(2)
    assert a == b and a != c
    assert max(abs(e) for e in a) <= n
    assert max(a) > 0.9 * n and min(a) < -0.9 * n  # spans the band
    assert abs(sum(a) / len(a)) < 0.05 * n


def test_contact_latches_until_reset() -> None:
    dev = Device()
    dev.apply({"Va": 0.0, "Vb": 10.0})
    for _ in range(200):
        dev.step()
    assert dev.limit_faults() == {2}
    x = dev.truth()["x"]
    assert x == pytest.approx(2 * NOMINAL.g0 - NOMINAL.d)
    dev.fail_safe()
    for _ in range(500):
        dev.step()
    assert dev.limit_faults() == {2} and dev.truth()["x"] == x  # stuck, as damage would be
    dev.reset()
    assert dev.limit_faults() == set() and dev.truth()["x1"] == 1.0


@pytest.mark.parametrize("cmd, held", [({"Va": 25.0, "Vb": 0.0}, (20.0, 0.0)),
                                       ({"Va": 0.0, "Vb": -1.0}, (0.0, 0.0)),
                                       ({"Va": float("nan"), "Vb": 0.0}, (1.0, 0.0))])
def test_command_out_of_range(cmd: dict, held: tuple) -> None:
    dev = Device()
    dev.apply({"Va": 1.0, "Vb": 0.0})
    dev.apply(cmd)
    assert 5 in dev.limit_faults()
    assert (dev.truth()["Va"], dev.truth()["Vb"]) == held
    dev.apply({"Va": 1.0, "Vb": 0.0})
    assert dev.limit_faults() == set()


def test_fail_safe_zeroes_voltages() -> None:
    dev = Device()
    dev.apply({"Va": 2.0, "Vb": 0.0})
    dev.fail_safe()
    assert (dev.truth()["Va"], dev.truth()["Vb"]) == (0.0, 0.0)


def test_spread_changes_the_unit_deterministically() -> None:
    a = Device(seed=4, options=DeviceOptions(spread=0.2))
    b = Device(seed=4, options=DeviceOptions(spread=0.2))
    assert a.params == b.params != NOMINAL
    assert a.dt == NOMINAL.dtau  # the time scale stays the nominal one


@pytest.mark.parametrize("kind, sign", [("step", 1.0), ("sine", 1.0)])
def test_disturbance_pushes_the_plate(kind: str, sign: float) -> None:
    dev = Device(options=DeviceOptions(disturbance=kind, disturbance_amplitude=0.2))
    for _ in range(100):  # 1 tau: the sine is still positive
        dev.step()
    assert sign * (dev.truth()["x1"] - 1.0) > 0.01
