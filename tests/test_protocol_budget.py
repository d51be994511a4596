"""Bus budget of the three devices on one bus."""

from __future__ import annotations

import pytest

from rig.errors import ConfigError
from rig.protocol import DEVICES, load_protocol
from rig.protocol.budget import bus_budget


def _classic_worst_bits(n: int) -> int:
    # ISO 11898 worst case for a standard ID, IFS included
    return 47 + 8 * n + (34 + 8 * n - 1) // 4


def test_three_devices_at_1khz_fit_under_70_percent() -> None:
    budget = bus_budget()
    expected = 0.0
    for device in DEVICES:
        proto = load_protocol(device)
        for codec, rate in ((proto.sensors, 1000), (proto.command, 1000), (proto.status, 10),
                            (proto.heartbeat, 10)):
            expected += _classic_worst_bits(codec.length) * rate / 1e6
    assert budget.load == pytest.approx(expected)
    assert budget.load < 0.70
    assert len(budget.rows) == 12


def test_rows_and_format() -> None:
    budget = bus_budget()
    text = budget.format()
    for row in budget.rows:
        assert row.name in text
        assert row.bits.total == _classic_worst_bits(row.length)
    assert f"{100 * budget.load:.2f}%" in text.splitlines()[-1]


@pytest.mark.parametrize("rate", [500, 1000, 2000])
def test_load_scales_with_tick_rate(rate: int) -> None:
    slow = sum(r.load for r in bus_budget(rate_hz=rate).rows if r.rate_hz != rate)
    fast = sum(r.load for r in bus_budget(rate_hz=rate).rows if r.rate_hz == rate)
    base_fast = sum(r.load for r in bus_budget().rows if r.rate_hz == 1000)
    assert fast == pytest.approx(base_fast * rate / 1000)
    assert slow == pytest.approx(sum(r.load for r in bus_budget().rows if r.rate_hz == 10))


def test_fd_with_brs_is_lighter_and_bitrate_halves() -> None:
    classic = bus_budget().load
    fd = bus_budget(fd=True, data_bitrate=5_000_000)
    assert fd.load < classic
    assert "BRS" in fd.format()
    assert bus_budget(bitrate=500_000).load == pytest.approx(2 * classic)


def test_one_device() -> None:
    assert bus_budget(devices=["gyro"]).load < bus_budget().load / 2.5


@pytest.mark.parametrize("kwargs", [{"bitrate": 0}, {"rate_hz": -1},
                                    {"data_bitrate": 5_000_000}, {"devices": ["pneumatic"]}])
def test_bad_settings(kwargs: dict) -> None:
    with pytest.raises(ConfigError):
        bus_budget(**kwargs)


@pytest.mark.parametrize("argv,bus", [([], "classic CAN 1 Mbit/s"),
                                      (["--fd", "--data-bitrate", "5000000"], "CAN FD 1/5 Mbit/s")])
def test_module_cli_prints_the_table(capsys, argv: list, bus: str) -> None:
    from rig.protocol.budget import main

    assert main(argv) == 0
    out = capsys.readouterr().out
    assert bus in out.splitlines()[0]
    fd = "--fd" in argv
    expected = bus_budget(fd=fd, data_bitrate=5_000_000 if fd else None).load
    assert out.splitlines()[-1].endswith(f"{100 * expected:.2f}%")
