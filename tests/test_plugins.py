"""Plugins: laws and devices by ``module:attr`` path and by entry point, and the errors naming what was tried."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from rig import devices, registry
from rig.errors import ConfigError
from rig.sim.lockstep import run_lockstep

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "hilrig-example"
EXAMPLE_SRC = EXAMPLE / "src"


@pytest.fixture
def example_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLE_SRC))
    monkeypatch.delenv(devices.ENV, raising=False)
    yield
    devices.unregister("motor")


@pytest.fixture
def installed_example(example_on_path, tmp_path, monkeypatch):
    """The example's entry points as an installed distribution would have them (a dist-info on sys.path)."""
    info = tmp_path / "hilrig_example-0.1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: hilrig-example\nVersion: 0.1.0\n")
    (info / "entry_points.txt").write_text(
        "[hilrig.devices]\nmotor = hilrig_example.motor:SPEC\nbroken = hilrig_example.nowhere:SPEC\n\n"
        "[hilrig.controllers]\nposition-p = hilrig_example.law:PositionP\n")
    monkeypatch.syspath_prepend(str(tmp_path))


def test_controller_by_module_path(example_on_path):
    law, scenario = registry.resolve("hydraulic", "hilrig_example.law:PositionP", "test1")
    assert law == "hilrig_example.law:PositionP"
    controller = registry.make_controller("hydraulic", law, scenario)
    assert controller.reference(0.5)[0] == pytest.approx(0.065)  # given the scenario: 55 + 10 sin(pi t) mm
    r = run_lockstep("hydraulic", law, scenario, duration=1.0)
    assert abs(r.monitor["e"][-200:]).max() < 0.02  # m


@pytest.mark.parametrize("text, says", [
    ("nosuch_pkg.laws:Law", "cannot import module 'nosuch_pkg.laws'"),
    ("hilrig_example.law:Nope", "has no attribute 'Nope'"),
    ("not-a-law", "unknown controller 'not-a-law' for hydraulic"),
])
def test_controller_errors_name_what_was_tried(example_on_path, text, says):
    with pytest.raises(ConfigError, match=says.replace("(", r"\(")):
        registry.resolve("hydraulic", text, None)


def test_controller_for_another_device_is_refused(example_on_path):
    with pytest.raises(ConfigError, match="is for hydraulic, not gyro"):
        registry.resolve("gyro", "hilrig_example.law:PositionP", None)


def test_device_errors_name_what_was_tried(example_on_path):
    with pytest.raises(ConfigError, match="unknown device 'toaster'.*module:attr"):
        devices.get("toaster")
    with pytest.raises(ConfigError, match="has no attribute 'NOPE'"):
        devices.get("hilrig_example.motor:NOPE")
    with pytest.raises(ConfigError, match="not a rig.devices.DeviceSpec"):
        devices.get("hilrig_example.motor:DT")


def test_entry_points_are_listed_unloaded_and_loaded_by_name(installed_example):
    assert "hilrig_example.motor" not in sys.modules or devices._registry.get("motor") is None
    assert {"motor", "broken"} <= set(devices.names())  # listed without importing them
    assert devices.get("motor").node_id == 4
    assert "position-p" in devices.controller_names()
    assert registry.resolve("hydraulic", "position-p", None) == ("position-p", "test2")
    r = run_lockstep("hydraulic", "position-p", "test1", duration=0.5)
    assert r.law == "position-p" and len(r.k) > 400
    with pytest.raises(ConfigError, match=r"entry point 'hilrig_example.nowhere:SPEC' \(hilrig.devices\) "
                                          "failed to load"):
        devices.get("broken")


def test_cli_accepts_a_device_path(example_on_path, tmp_path):
    from rig.cli.common import device_name
    assert device_name("hilrig_example.motor:SPEC") == "motor"


@pytest.mark.slow
@pytest.mark.realtime
def test_example_package_in_a_fresh_venv(tmp_path):
    """The example installed (not editable) beside hilrig; its own suite passes with the plugin."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True, timeout=300)
    if sys.prefix != sys.base_prefix:
        # this suite runs in a venv itself: --system-site-packages reached the base interpreter's
        # packages, not this venv's (hilrig, pytest); the new venv sees them after its own
        own = next((venv / "lib").glob("python*/site-packages"))
        outer = sorted({sysconfig.get_paths()[k] for k in ("purelib", "platlib")})
        (own / "outer_env.pth").write_text("".join(f"import site; site.addsitedir({p!r})\n" for p in outer))
    py = venv / "bin" / "python"
    pip = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", str(EXAMPLE)],
                         capture_output=True, text=True, timeout=600)
    if pip.returncode != 0 and "setuptools" in pip.stderr:
        pytest.skip(f"no build backend for the example: {pip.stderr[-300:]}")
    assert pip.returncode == 0, pip.stderr
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", devices.ENV)}
    run = subprocess.run([str(py), "-m", "pytest", "-q", "-p", "no:cacheprovider", "--rootdir", str(tmp_path),
                          "-c", os.devnull, str(EXAMPLE / "tests")], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert "4 passed" in run.stdout
    by_ep = subprocess.run([str(py), "-m", "rig.cli.main", "run", "hydraulic", "--controller", "position-p",
                            "--duration", "1", "--out", str(tmp_path / "logs"), "--realtime", "off",
                            # a loaded machine may stall a process beyond the 20 ms default
                            "--watchdog-ms", "500"],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert by_ep.returncode == 0, by_ep.stdout + by_ep.stderr
    assert "controller position-p" in by_ep.stdout
