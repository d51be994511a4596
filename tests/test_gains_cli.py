"""``rig run/control --gains FILE``: the controller runs the law with a gains file's tuned gains.

The gains file is one written as ``rig tune`` writes it (:func:`rig.sim.tune.write_gains`), with
gains far from the law's defaults, so that a run with the defaults answers differently.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import rig_cli
from rig.sim.replay import read_frames, read_settings, read_skipped, through_controller
from rig.sim.tune import TuneResult, tuned_controller, write_gains

GAINS = {"kp": 40.0, "ki": 900.0}  # hydraulic pi, far from its defaults


def gains_file(path: Path, device: str = "hydraulic", law: str = "pi",
               gains: dict[str, float] | None = None) -> Path:
    return write_gains(path, TuneResult(device, law, "train", 0, dict(gains or GAINS), 1e-5, 10, 5, 2, 1.0))


def rig(*argv: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rig.cli.main", *argv], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.parametrize("argv, named", [
    (("control", "gyro"), "not gyro"),
    (("control", "hydraulic", "--controller", "bc-td"), "not hydraulic law bc-td"),
    (("run", "hydraulic", "--controller", "bc-td"), "not hydraulic law bc-td"),
    (("run", "electrostatic"), "not electrostatic"),
])
def test_a_gains_file_of_another_device_or_law_is_refused_in_one_line(tmp_path, argv, named):
    path = gains_file(tmp_path / "pi.toml")
    out = rig_cli(*argv, "--gains", str(path), "--out", str(tmp_path)) if argv[0] == "run" else \
        rig_cli(*argv, "--gains", str(path), "--duration", "0.1")
    assert out.returncode == 2, out  # a ConfigError: the command line asked for it
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert f"gains file {path} is for hydraulic law pi" in lines[0] and named in lines[0], lines[0]
    assert not list(tmp_path.glob("*.mcap"))  # refused before anything started


def test_a_bad_gains_file_is_refused(tmp_path):
    path = gains_file(tmp_path / "bad.toml", gains={"kp": 1.0, "nonsense": 2.0})
    out = rig_cli("control", "hydraulic", "--gains", str(path), "--duration", "0.1")
    assert out.returncode == 2 and "nonsense" in out.stderr, out


@pytest.mark.realtime
def test_rig_run_with_a_tuned_gains_file_runs_the_law_with_those_gains(tmp_path):
    path = gains_file(tmp_path / "hydraulic-pi.toml")
    report = tmp_path / "report.json"
    # the gains are the subject, not the watchdog: 500 ms rides out a stall of a loaded machine
    out = rig("run", "hydraulic", "--duration", "1", "--gains", str(path), "--out", str(tmp_path / "rec"),
              "--report", str(report), "--watchdog-ms", "500", "--scenario", "test2")
    assert out.returncode == 0, out.stdout + out.stderr
    assert f"tuned gains ({path}): kp = 40, ki = 900" in out.stdout
    data = json.loads(report.read_text())
    assert data["settings"]["law"] == "pi"  # the file's law: no --controller given
    assert data["reports"]["controller"]["gains"] == GAINS
    assert data["reports"]["controller"]["gains_file"] == str(path.resolve())
    (mcap,) = (tmp_path / "rec").glob("*.mcap")
    assert read_settings(mcap)["gains"] == GAINS
    frames, skipped = read_frames(mcap), read_skipped(mcap)
    tuned = through_controller(frames, "hydraulic", "pi", "test2", skipped=skipped,
                               controller=tuned_controller("hydraulic", "pi", "test2", GAINS))
    assert tuned.bit_identical, (tuned.pairs, tuned.differing, tuned.missing, tuned.first_difference)
    assert tuned.pairs > 300  # 1 s at 1 kHz, less what a loaded machine's start-up costs
    default = through_controller(frames, "hydraulic", "pi", "test2", skipped=skipped)
    assert default.differing > 0.9 * default.pairs  # the default gains answer otherwise


@pytest.mark.slow  # a real rig tune: ~4 s of CPU
def test_rig_tune_output_is_what_rig_control_takes(tmp_path):
    """``rig tune``'s own file (a budget of 10) passes rig control's check and builds the law."""
    path = tmp_path / "tuned.toml"
    out = rig("tune", "hydraulic", "--controller", "pi", "--budget", "10", "--out", str(path), "--quiet",
              timeout=600.0)
    assert out.returncode == 0, out.stderr
    from rig.sim.tune import gains_for
    g = gains_for(path, "hydraulic", None)
    assert g.controller == "pi" and set(g.gains) == {"kp", "ki"}
    law = tuned_controller("hydraulic", g.controller, "test2", g.gains).law
    assert (law.kp, law.ki) == (g.gains["kp"], g.gains["ki"])
