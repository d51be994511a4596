"""Bad input: one clear ``error:`` line, the right exit code, no traceback, nothing lost."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import wait_bus, wait_frames
from rig.cli.main import main
from rig.sim.lockstep import run_lockstep
from rig.protocol import load_protocol
from rig.recording import McapRecorder
from rig.recording.reader import Truncation, read_messages

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("rec") / "good.mcap"
    r = run_lockstep("hydraulic", ticks=400, keep_frames=True)
    with McapRecorder(path, chunk_size=2048) as rec:  # many small chunks, as a live recorder's
        for m in r.frames:
            rec.write_frame(m, timestamp_ns=1_700_000_000_000_000_000 + round(m.timestamp * 1e9))
    return path


def _one_error(capsys, code: int, argv: list[str]) -> str:
    assert main(argv) == code
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "Traceback" not in err, err
    assert len(err.splitlines()) == 1, err
    return err


def _bad_files(recording: Path, tmp: Path) -> dict[str, Path]:
    data = recording.read_bytes()
    out = {"truncated": data[: len(data) // 2], "garbage": os.urandom(4096),
           "empty": b"", "text": b"this is not a recording\n" * 20,
           "header-only": data[:40]}
    paths = {}
    for name, blob in out.items():
        paths[name] = tmp / f"{name}.mcap"
        paths[name].write_bytes(blob)
    foreign = tmp / "foreign.mcap"  # a valid MCAP of someone else: JSON on a topic of theirs
    from mcap.writer import Writer
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("pose", "jsonschema", b"{}")
        cid = w.register_channel("/robot/pose", "json", sid)
        for i in range(10):
            w.add_message(cid, i, b'{"x": 1}', i)
        w.finish()
    paths["foreign"] = foreign
    return paths


@pytest.mark.parametrize("name", ["truncated", "garbage", "empty", "text", "header-only", "foreign",
                                  "missing"])
@pytest.mark.parametrize("command", ["view", "replay"])
def test_bad_recordings(capsys, tmp_path, recording, name, command):
    path = _bad_files(recording, tmp_path).get(name, tmp_path / "missing.mcap")
    argv = (["view", str(path), "--save", str(tmp_path / "out.rrd")] if command == "view"
            else ["replay", str(path), "--through-controller"])
    code = main(argv)
    err = capsys.readouterr().err.strip()
    if name == "truncated" and code == 0:
        return  # a cut-off tail is read up to the damage, with a warning: that is the design
    assert code in (1, 2) and err.startswith("error: ") and "Traceback" not in err, (code, err)
    assert "internal error" not in err, err


def test_truncated_recording_keeps_what_was_written(recording, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = recording.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.5)])
    full = sum(1 for _ in read_messages(recording))
    kept = sum(1 for _ in read_messages(cut, truncation=Truncation.STOP))
    assert 0 < kept < full


@pytest.mark.parametrize("argv, code, needle", [
    (["run", "hydraulic", "--duration", "-1"], 2, None),
    (["run", "hydraulic", "--duration", "nan"], 2, None),
    (["run", "nosuch"], 2, None),
    (["run", "hydraulic", "--controller", "nosuch"], 2, "unknown controller"),
    (["run", "hydraulic", "--scenario", "nosuch"], 2, "unknown scenario"),
    (["run", "hydraulic", "--watchdog-ms", "0"], 2, "--watchdog-ms"),
    (["run", "hydraulic", "--fault", "explode"], 2, "unknown fault kind"),
    (["run", "hydraulic", "--fault", "drop:rate=7"], 2, "probability"),
    (["run", "hydraulic", "--fault", "stuck:signal=Position,start=3,end=1"], 2, "window"),
    (["device", "hydraulic", "--node-id", "300"], 2, None),
    (["campaign", "hydraulic", "--study-runs", "-3"], 2, "--study-runs"),
])
def test_bad_cli_values(capsys, argv, code, needle):
    if needle is None:  # argparse's own usage error: exit 2, a usage line and "error:"
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2 and "error:" in capsys.readouterr().err
        return
    err = _one_error(capsys, code, argv)
    assert needle in err


@pytest.mark.parametrize("text, needle", [
    ("[[fault]\nkind=", "not valid TOML"),
    ('[[fault]]\nkind = "drop"\nrate = "lots"\n', "not a number"),
    ('[[fault]]\nkind = "warp"\n', "unknown fault kind"),
    ('[strange]\nx = 1\n', "unknown section"),
    ('[[fault]]\nkind = "stuck"\nsignal = "Position"\nstart = 5\nend = 1\n', "window"),
])
def test_bad_fault_files(capsys, tmp_path, text, needle):
    path = tmp_path / "faults.toml"
    path.write_text(text)
    assert needle in _one_error(capsys, 2, ["run", "hydraulic", "--faults", str(path)])


@pytest.mark.realtime
def test_bus_vanishes_mid_run(tmp_path):
    """Kill the embedded bus server under a running device: one error line, exit 1, no traceback."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    chan = f"bad{os.getpid()}"
    rig = [sys.executable, "-m", "rig.cli.main"]
    server = subprocess.Popen(rig + ["bus", "serve", "--channel", chan], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_bus(chan, server)
        device = subprocess.Popen(rig + ["device", "hydraulic", "--channel", chan, "--auto-start",
                                         "--realtime", "off", "--quiet", "--duration", "30"],
                                  env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        wait_frames(chan, load_protocol("hydraulic").heartbeat.frame_id, 2, "device heartbeat",
                    watch=[device])  # it runs: the bus is open and its loop is going
        os.kill(server.pid, signal.SIGKILL)
        server.wait(5)
        _, err = device.communicate(timeout=15)
    finally:
        for p in (server,):
            if p.poll() is None:
                p.kill()
    lines = [line for line in err.strip().splitlines() if line]
    assert device.returncode == 1, err
    assert "Traceback" not in err and lines[-1].startswith("error: ") and "bus" in lines[-1].lower(), err
