"""Input that used to get through: each is refused up front with one clear line."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from rig.cli.main import main
from rig.protocol import load_protocol

ROOT = Path(__file__).resolve().parents[1]


def one_error(capsys, code: int, argv: list[str]) -> str:
    assert main(argv) == code
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and "internal error" not in err, err
    return err


@pytest.mark.parametrize("value", ["1e20", "nan", "inf", "0", "10001", "2.5"])
def test_watchdog_out_of_range_is_refused(capsys, value):
    for cmd in (["run", "hydraulic"], ["device", "hydraulic"]):
        assert "1..10000 ms" in one_error(capsys, 2, [*cmd, "--watchdog-ms", value])


@pytest.mark.parametrize("spec, needle", [
    ("delay:delay=nan", "delay must be a finite number"),
    ("drop:start=nan", "start must be a finite number"),
    ("drop:rate=nan", "rate must be a finite number"),
    ("drop:end=nan", "end must be a number"),
    ("stuck:signal=Position,start=nan", "window"),
    ("bias:signal=Position,value=inf", "value=inf"),
])
def test_nan_and_inf_in_fault_specs_are_refused(capsys, spec, needle):
    assert needle in one_error(capsys, 2, ["run", "hydraulic", "--fault", spec])


def test_a_sensor_fault_on_an_unknown_signal_names_the_real_ones(capsys):
    err = one_error(capsys, 2, ["run", "hydraulic", "--fault", "stuck:signal=Nope"])
    assert "'Nope'" in err and "Position" in err and "P1" in err


def test_a_binary_fault_file_gives_one_clear_line(capsys, tmp_path):
    path = tmp_path / "faults.toml"
    path.write_bytes(bytes(range(256)) * 4)
    assert "not a TOML text file" in one_error(capsys, 2, ["run", "hydraulic", "--faults", str(path)])


def test_replay_of_an_empty_file_says_it_is_empty(capsys, tmp_path):
    path = tmp_path / "empty.mcap"
    path.touch()
    err = one_error(capsys, 1, ["replay", str(path), "--through-controller", "bc-td"])
    assert "is empty (0 bytes)" in err


@pytest.mark.realtime
def test_dropping_every_sensor_frame_is_called_injected(tmp_path):
    """All sensor frames dropped on purpose: the run fails, blaming the injection, not the device."""
    sensors = load_protocol("hydraulic").sensors.frame_id
    env = dict(os.environ, PYTHONPATH=str(ROOT), HILRIG_RUNTIME_DIR=str(tmp_path / "rt"))
    proc = subprocess.run([sys.executable, "-m", "rig.cli.main", "run", "hydraulic", "--duration", "2",
                           "--out", str(tmp_path), "--fault", f"drop:ids=0x{sensors:03X},rate=1.0"],
                          env=env, capture_output=True, text=True, timeout=120)
    problems = [line for line in proc.stdout.splitlines() if line.startswith("problem:")]
    assert proc.returncode == 1
    assert "the loss was injected" in problems[0] and "heartbeats were seen" in problems[0], proc.stdout
    assert "is the device running" not in proc.stdout
    # the board's heartbeats said it was up: the controller stopped waiting 2 s on, not 15
    assert "no sensor frame within 2 s of the board's heartbeat in OPERATIONAL" in proc.stdout, proc.stdout
