"""The gyroscope board without its bus: options, seeding, drive, sensing, faults."""

from __future__ import annotations

import math
import random
import statistics
from dataclasses import asdict

import pytest

from firmware_sim.gyro.board import Device, DeviceOptions
from firmware_sim.gyro.params import NOMINAL, SPREAD_FIELDS
from rig.errors import ConfigError, FrameError


def trace(dev: Device, n: int, force: tuple[float, float] = (50.0, -20.0)) -> list[dict]:
    out = []
    for _ in range(n):
        dev.apply({"ForceX": force[0], "ForceY": force[1], "Enable": 1})
        dev.step()
        out.append({**dev.sense(), **dev.truth()})
    return out


def test_contract_attributes() -> None:
    dev = Device()
    assert dev.name == "gyro" and dev.dt == 1e-3
    assert set(dev.sense()) == {"PosX", "PosY"}   # positions only: the board has no velocity pick-off
    assert NOMINAL.slow_motion == pytest.approx(1000.0)


@pytest.mark.parametrize("opts", [DeviceOptions(), DeviceOptions(noise=True, noise_std=3e-4),
                                  DeviceOptions(disturbance="random", spread=0.2,
                                                x0=(0.1, 0.0, 0.0, 1.0))])
def test_options_round_trip_through_a_mapping(opts: DeviceOptions) -> None:
    assert DeviceOptions.from_mapping(asdict(opts)) == opts


@pytest.mark.parametrize("mapping,word", [({"nosie": True}, "nosie"),
                                          ({"disturbance": "square"}, "disturbance"),
                                          ({"spread": 1.5}, "spread"),
                                          ({"noise_std": -1.0}, "noise_std"),
                                          ({"x0": [0, 0]}, "x0")])
def test_bad_options_raise_config_error_naming_the_key(mapping: dict, word: str) -> None:
    with pytest.raises(ConfigError, match=word):
        DeviceOptions.from_mapping(mapping)


def test_random_disturbance_is_seeded_and_reset_replays_it() -> None:
    opts = DeviceOptions(disturbance="random")
    a, b, c = Device(seed=3, options=opts), Device(seed=3, options=opts), Device(seed=4, options=opts)
    ta, tb, tc = trace(a, 200), trace(b, 200), trace(c, 200)
    assert ta == tb and ta != tc
    a.reset()
    assert trace(a, 200) == ta


def test_random_disturbance_has_zero_mean_and_the_paper_variance() -> None:
    dev = Device(seed=1, options=DeviceOptions(disturbance="random"))
    d = [row["dx"] for row in trace(dev, 20_000)]
    # 20 000 draws: the mean's standard error is 10/sqrt(2e4) = 0.07
    assert abs(statistics.fmean(d)) < 0.3
    assert statistics.pstdev(d) == pytest.approx(10.0, rel=0.03)
    assert max(abs(v) for v in d) <= 10.0 * math.sqrt(3.0)   # uniform: bounded


def test_sine_disturbance_is_sampled_at_mid_tick() -> None:
    dev = Device(options=DeviceOptions(disturbance="sine", disturbance_omega=2.0))
    rows = trace(dev, 50)
    for k, row in enumerate(rows):
        assert row["dx"] == pytest.approx(10.0 * math.sin(2.0 * (k + 0.5) * 1e-3))


@pytest.mark.parametrize("noise", [False, True])
def test_sensing_noise_on_and_off(noise: bool) -> None:
    dev = Device(seed=2, options=DeviceOptions(noise=noise, noise_std=2e-4, disturbance="none"))
    rows = trace(dev, 5000)
    err = [row["PosX"] - row["x"] for row in rows]
    if noise:
        assert statistics.pstdev(err) == pytest.approx(2e-4, rel=0.05)
    else:
        assert max(abs(e) for e in err) == 0.0


def test_drive_saturates_and_reports_command_out_of_range() -> None:
    dev = Device(options=DeviceOptions(disturbance="none"))
    dev.apply({"ForceX": 5000.0, "ForceY": -10.0})
    assert dev.limit_faults() == {5}
    dev.step()
    assert dev.truth()["fx"] == NOMINAL.drive_limit
    dev.apply({"ForceX": 2999.0, "ForceY": float("nan")})
    assert dev.limit_faults() == {5} and dev.truth()["fy"] == 0.0
    dev.apply({"ForceX": 2999.0, "ForceY": -2999.0})
    assert dev.limit_faults() == set()


def test_missing_command_signal_raises_frame_error() -> None:
    with pytest.raises(FrameError, match="ForceY"):
        Device().apply({"ForceX": 1.0})


def test_fail_safe_zeroes_the_drive_and_the_mass_rings_down() -> None:
    dev = Device(options=DeviceOptions(disturbance="none"))
    trace(dev, 500, force=(300.0, 300.0))
    dev.fail_safe()
    amp0 = max(abs(dev.truth()["x"]), 1e-9)
    for _ in range(5000):
        dev.step()
    assert dev.truth()["fx"] == 0.0 and dev.truth()["fy"] == 0.0
    assert abs(dev.truth()["x"]) < 2 * amp0   # no drive: no growth, only damped ringing


def test_parameter_spread_is_seeded_bounded_and_only_on_k_and_d() -> None:
    opts = DeviceOptions(spread=0.2)
    a, b, c = Device(seed=5, options=opts), Device(seed=5, options=opts), Device(seed=6, options=opts)
    assert a.params == b.params and a.params != c.params
    for name in SPREAD_FIELDS:
        ratio = getattr(a.params, name) / getattr(NOMINAL, name)
        assert 0.8 <= ratio <= 1.2
    assert a.params.omega_z == NOMINAL.omega_z
    assert Device(seed=5).params == NOMINAL


def test_spread_rejects_fraction_outside_unit_interval() -> None:
    with pytest.raises(ValueError, match="fraction"):
        NOMINAL.spread(random.Random(0), -0.1)
