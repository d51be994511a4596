"""HILRIG_TIMEOUT_SCALE: start-up deadlines scale with the machine (the vcan guest sets 20)."""

from __future__ import annotations

import pytest

from rig.errors import ConfigError
from rig.realtime.timeouts import ENV, scale, scaled


def test_default_is_the_host_speed(monkeypatch):
    monkeypatch.delenv(ENV, raising=False)
    assert (scale(), scaled(15.0)) == (1.0, 15.0)


@pytest.mark.parametrize("text,factor", [("20", 20.0), (" 1.5 ", 1.5), ("1", 1.0), ("", 1.0)])
def test_the_factor_multiplies_a_deadline(monkeypatch, text, factor):
    monkeypatch.setenv(ENV, text)
    assert scaled(10.0) == pytest.approx(10.0 * factor)


@pytest.mark.parametrize("text", ["fast", "0.5", "0", "-3", "nan", "inf"])
def test_a_bad_factor_is_one_clear_error(monkeypatch, text):
    monkeypatch.setenv(ENV, text)
    with pytest.raises(ConfigError, match=ENV) as err:
        scaled(10.0)
    assert "\n" not in str(err.value)
