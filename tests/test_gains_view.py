"""A run with tuned gains is rebuilt offline (``rig view``, ``rig replay --through-controller``) and
streamed live (``rig run --view``) with those gains: the recording's by default, a gains file's on
``--gains``; recorded gains are input from anywhere and checked as a gains file is.

The recording is a lockstep run of the servo valve's ``pi`` law with gains far from its defaults
(tests/test_gains_cli.py's), written as ``rig run`` writes its settings event.
"""

from __future__ import annotations

import inspect
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest

from rig import registry
from rig.cli.main import main
from rig.recording import McapRecorder, SignalDecoders
from rig.sim.lockstep import run_lockstep
from rig.sim.replay import rebuild
from rig.sim.tune import tuned_controller
from test_gains_cli import GAINS, gains_file

DEVICE, LAW, SCENARIO = "hydraulic", "pi", "test2"
DEFAULTS = {k: p.default for k, p in inspect.signature(registry.controller_module(DEVICE).LAWS[LAW]).parameters.items()
            if k in GAINS}


def write_recording(path: Path, frames, gains: object) -> Path:
    with McapRecorder(path, decoders=SignalDecoders.for_devices({DEVICE: 1})) as rec:
        rec.write_event("settings", "run settings", source="test",
                        detail={"device": DEVICE, "controller": LAW, "scenario": SCENARIO, "gains": gains})
        for m in frames:
            rec.write_frame(m, timestamp_ns=int(round((100.0 + m.timestamp) * 1e9)))
    return path


@pytest.fixture(scope="module")
def tuned_run():
    return run_lockstep(DEVICE, LAW, SCENARIO, duration=0.5, keep_frames=True,
                        controller=tuned_controller(DEVICE, LAW, SCENARIO, GAINS))


@pytest.fixture(scope="module")
def recording(tmp_path_factory, tuned_run):
    return write_recording(tmp_path_factory.mktemp("rec") / "tuned.mcap", tuned_run.frames, GAINS)


@pytest.fixture
def default_gains(tmp_path):
    """A gains file of the law's own defaults: forcing them must not reproduce the tuned run."""
    assert set(DEFAULTS) == set(GAINS) and DEFAULTS != GAINS
    return gains_file(tmp_path / "defaults.toml", gains=DEFAULTS)


def test_replay_through_the_controller_runs_the_recorded_gains(recording, capsys):
    assert main(["replay", str(recording), "--through-controller"]) == 0
    out = capsys.readouterr().out
    line = out.splitlines()[0]  # the recorder writes the settings' keys sorted
    assert "with the gains of the recording: " in line and "kp = 40" in line and "ki = 900" in line, out
    assert "bit-identical to the recording" in out and "differing: 0" in out, out


def test_replay_with_the_default_gains_differs(recording, default_gains, capsys):
    """The must-fail case: the defaults (the old behaviour) do not answer as the tuned run did."""
    assert main(["replay", str(recording), "--through-controller", "--gains", str(default_gains)]) == 0
    out = capsys.readouterr().out
    assert f"with the gains of {default_gains}: kp = 90, ki = 10" in out, out
    assert "bit-identical" not in out and "max |difference| SpoolCmd" in out, out
    answered = int(out.split("sensor frames answered: ")[1].split(",")[0])
    differing = int(out.split("differing: ")[1].split(",")[0])
    assert answered > 400 and differing > 0.9 * answered, out  # 0.5 s at 1 kHz, in lockstep


def test_replay_with_the_recorded_gains_file_is_bit_identical(recording, tmp_path, capsys):
    path = gains_file(tmp_path / "tuned.toml")
    assert main(["replay", str(recording), "--through-controller", LAW, "--gains", str(path)]) == 0
    assert "bit-identical to the recording" in capsys.readouterr().out


@pytest.mark.parametrize("argv, named", [
    (("--through-controller", "bc-td"), "not hydraulic law bc-td"),
    (("--through-controller", "--device", "gyro"), "not gyro"),
])
def test_replay_refuses_a_gains_file_of_another_law_or_device(recording, tmp_path, capsys, argv, named):
    path = gains_file(tmp_path / "pi.toml")
    assert main(["replay", str(recording), *argv, "--gains", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert f"gains file {path} is for hydraulic law pi" in err and named in err and len(err.splitlines()) == 1, err


def test_replay_onto_a_bus_takes_no_gains(recording, tmp_path, capsys):
    assert main(["replay", str(recording), "--onto-bus", "--gains", str(gains_file(tmp_path / "g.toml"))]) == 2
    assert "--gains needs --through-controller" in capsys.readouterr().err


def test_view_rebuilds_the_internals_with_the_recorded_gains(recording, tuned_run, tmp_path, capsys):
    rrd = tmp_path / "view.rrd"
    assert main(["view", str(recording), "--save", str(rrd)]) == 0
    out = capsys.readouterr().out
    assert "hydraulic: pi rebuilt with the gains of the recording: ki = 900, kp = 40; commands " \
        "bit-identical to the recording" in out, out
    assert rrd.stat().st_size > 0
    # the internals shown are the tuned run's own: the law's command of every tick
    ((law, replay),) = rebuild(recording)
    assert law.gains == GAINS
    u = np.array([v["u"] for _t, v in replay.monitor])
    assert u.size > 400 and np.array_equal(u, tuned_run.monitor["u"][:u.size])


def test_view_with_the_default_gains_differs(recording, tuned_run, default_gains, tmp_path, capsys):
    assert main(["view", str(recording), "--save", str(tmp_path / "v.rrd"), "--gains", str(default_gains)]) == 0
    assert "kp = 90, ki = 10; commands differ from the recording" in capsys.readouterr().out
    ((_law, replay),) = rebuild(recording, gains_file=default_gains)
    u = np.array([v["u"] for _t, v in replay.monitor])
    assert not np.array_equal(u, tuned_run.monitor["u"][:u.size])


def test_view_refuses_a_gains_file_of_another_device(recording, tmp_path, capsys):
    path = gains_file(tmp_path / "pi.toml")
    other, rrd = tmp_path / "gyro.mcap", tmp_path / "v.rrd"
    with McapRecorder(other, decoders=SignalDecoders.for_devices({"gyro": 1})) as rec:
        rec.write_event("settings", "run settings", source="test",
                        detail={"device": "gyro", "controller": "pd"})
    assert main(["view", str(other), "--save", str(rrd), "--gains", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"gains file {path} is for hydraulic law pi, not gyro" in err, err
    assert not rrd.exists()  # refused before anything was written


def test_of_several_boards_each_is_rebuilt_with_its_own_gains(tuned_run, tmp_path, default_gains):
    """A several-board recording lists each board's gains; a gains file is for its device's board."""
    path = tmp_path / "boards.mcap"
    boards = [{"device": DEVICE, "controller": LAW, "scenario": SCENARIO, "gains": GAINS},
              {"device": "gyro", "controller": "pd", "scenario": None, "gains": None}]
    with McapRecorder(path, decoders=SignalDecoders.for_devices({DEVICE: 1, "gyro": 2})) as rec:
        rec.write_event("settings", "run settings", source="test", detail={"boards": boards})
        for m in tuned_run.frames:
            rec.write_frame(m, timestamp_ns=int(round((100.0 + m.timestamp) * 1e9)))
    (hyd, hyd_replay), (gyro, _) = rebuild(path)
    assert (hyd.gains, gyro.gains) == (GAINS, None) and hyd_replay.bit_identical
    (hyd, hyd_replay), (gyro, _) = rebuild(path, gains_file=default_gains)
    assert (hyd.gains, gyro.gains) == (DEFAULTS, None) and not hyd_replay.bit_identical


HOSTILE = [
    ({"kp": math.nan, "ki": 900.0}, "gain 'kp' must be finite"),
    ({"kp": 40.0, "ki": math.inf}, "gain 'ki' must be finite"),
    ({"kp": 40.0, "nonsense": 1.0}, "'nonsense'"),
    ({"kp": "40"}, "gain 'kp' must be a number"),
    ({"kp": True}, "gain 'kp' must be a number"),
    ({"kp": [40]}, "gain 'kp' must be a number"),
    ({"scenario": 1.0}, "'scenario' is not a gain of hydraulic law pi"),
    ({"kp": 10 ** 400}, "gain 'kp' must be finite"),
    ([40.0, 900.0], "gains must map names to numbers, got list"),
    ("kp=40", "gains must map names to numbers, got str"),
]


@pytest.mark.parametrize("gains, named", HOSTILE)
def test_a_recording_with_malformed_gains_is_refused_naming_the_key(tuned_run, tmp_path, capsys, gains, named):
    path = write_recording(tmp_path / "hostile.mcap", tuned_run.frames[:200], gains)
    assert main(["replay", str(path), "--through-controller"]) == 1  # a bad recording, not a bad flag
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"recording {path}: recorded gains of hydraulic" in err, err
    assert named in err and "internal error" not in err, err
    rrd = tmp_path / "v.rrd"
    assert main(["view", str(path), "--save", str(rrd)]) == 1
    assert named in capsys.readouterr().err and not rrd.exists()


def test_a_gains_file_with_a_nan_is_refused_too(tmp_path):
    """One check for both: the gains file's reading refuses what a recording's does."""
    from rig.errors import ConfigError
    from rig.sim.tune import load_gains

    path = tmp_path / "nan.toml"
    path.write_text('device = "hydraulic"\ncontroller = "pi"\n\n[gains]\nkp = nan\nki = 900.0\n')
    with pytest.raises(ConfigError, match="gain 'kp' must be finite"):
        load_gains(path)


def test_the_live_node_of_a_tuned_run_runs_its_gains(tmp_path, monkeypatch):
    """``rig run --view --gains`` starts the live node with ``--gains``, and the node's law has them."""
    from rig.cli import live
    from rig.realtime.conductor import Rig, RigSettings

    path = gains_file(tmp_path / "pi.toml")
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # the run folder under tmp_path
    settings = RigSettings(DEVICE, LAW, SCENARIO, 1.0, 0, 100, tmp_path / "run.mcap", ("--channel", "x"),
                           view_save=tmp_path / "live.rrd", gains_file=path, gains=GAINS)
    rig = Rig(settings)
    started: list[list[str]] = []
    monkeypatch.setattr(rig, "_child", lambda name, argv, **_: started.append(argv) or _Child())
    monkeypatch.setattr(rig, "_wait_file", lambda *a, **k: None)
    rig._start_live()
    ((argv,),) = [started]
    assert argv[1:3] == ["-m", "rig.cli.live"]
    assert argv[argv.index("--gains") + 1] == str(path.resolve()), argv
    law, scenario, controller = live._law(live._parser().parse_args(argv[3:]))
    assert (law, scenario) == (LAW, SCENARIO)
    assert (controller.law.kp, controller.law.ki) == (GAINS["kp"], GAINS["ki"])
    view = live.LiveView(None, DEVICE, law=law, scenario=scenario, controller=controller)
    assert view.node is not None and view.node.controller is controller


def test_the_live_node_of_a_default_run_gets_no_gains(tmp_path, monkeypatch):
    from rig.realtime.conductor import Rig, RigSettings

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    rig = Rig(RigSettings(DEVICE, LAW, SCENARIO, 1.0, 0, 100, tmp_path / "run.mcap", ("--channel", "x"),
                          view_save=tmp_path / "live.rrd"))
    started: list[list[str]] = []
    monkeypatch.setattr(rig, "_child", lambda name, argv, **_: started.append(argv) or _Child())
    monkeypatch.setattr(rig, "_wait_file", lambda *a, **k: None)
    rig._start_live()
    assert "--gains" not in started[0]


def test_the_live_node_refuses_a_gains_file_of_another_law(tmp_path, capsys):
    from rig.cli import live

    path = gains_file(tmp_path / "pi.toml")
    argv = [DEVICE, "--channel", "x", "--save", str(tmp_path / "l.rrd"), "--controller", "bc-td",
            "--gains", str(path)]
    assert live.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: gains file {path} is for hydraulic law pi, not hydraulic law bc-td", err
    assert not (tmp_path / "l.rrd").exists()


class _Child:
    """What ``Rig._start_live`` does with the live node's child: marks its exit as expected."""

    expected_exit = False
