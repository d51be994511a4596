"""``rig export``: a recording's frames to other tools' log formats, read back by those tools.

The recording is a short lockstep run written with the recorder, at epoch times;
each export is read back with python-can's readers, the .mf4 with asammdf in a
process of its own (decoded with the DBC), the .log with ``cantools decode``.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import can
import pytest

from conftest import NO_MF4_ENV, rig_cli
from rig.sim.lockstep import run_lockstep
from rig.protocol import dbc_path, load_protocol
from rig.recording import McapRecorder
from rig.recording.reader import read_messages
from rig.recording.signals import SignalDecoders

EPOCH0 = 1_797_000_000.0  # 2026-12: a recording's frames are stamped in epoch seconds


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("export") / "hyd.mcap"
    run = run_lockstep("hydraulic", "bc-td", "test2", duration=0.3, keep_frames=True)
    with McapRecorder(path, decoders=SignalDecoders.for_devices({"hydraulic": 1})) as rec:
        for m in run.frames:
            m.timestamp += EPOCH0
            rec.write_frame(m)
    return path


def rig(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rig.cli.main", *args], capture_output=True,
                          text=True, timeout=120, **kw)


def frames_of(path: Path) -> list[tuple[int, bytes, float]]:
    return [(m.arbitration_id, bytes(m.data), m.timestamp) for m in read_messages(path)]


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".log", ".csv", ".trc"])
def test_export_reads_back_with_python_cans_reader(recording, tmp_path, suffix):
    out = tmp_path / f"x{suffix}"
    done = rig("export", str(recording), "--to", str(out))
    assert done.returncode == 0, done.stderr
    want = frames_of(recording)
    assert f"{len(want)} frames" in done.stdout
    got = [(m.arbitration_id, bytes(m.data), m.timestamp) for m in can.LogReader(str(out))
           if not m.is_error_frame]
    assert [(i, d) for i, d, _ in got] == [(i, d) for i, d, _ in want]
    if suffix in (".blf", ".log", ".csv"):  # formats that keep absolute time
        assert abs(got[0][2] - want[0][2]) < 1e-3 and got[0][2] > 1.7e9


@pytest.mark.slow  # asammdf in a process of its own: ~2.3 s
def test_mf4_opens_in_asammdf_with_the_right_date_and_decodes_with_the_dbc(recording, tmp_path):
    if importlib.util.find_spec("asammdf") is None:
        pytest.skip("asammdf is the mf4 extra")
    # as a user runs it: python-can with its MF4 support (the suite's processes start without it)
    env = {k: v for k, v in os.environ.items() if k != NO_MF4_ENV}
    out = tmp_path / "x.mf4"
    done = rig("export", str(recording), "--to", str(out), env=env)
    assert done.returncode == 0, done.stderr
    script = f"""
import json, sys
from asammdf import MDF
mdf = MDF({str(out)!r})
decoded = mdf.extract_bus_logging({{"CAN": [({str(dbc_path("hydraulic"))!r}, 0)]}})
names = [ch.name for g in decoded.groups for ch in g.channels]
pos = decoded.get("Position")
print(json.dumps({{"start": mdf.header.start_time.timestamp(), "names": names,
                  "n": len(pos.samples), "first": float(pos.samples[0])}}))
"""
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout.strip().splitlines()[-1])
    assert abs(info["start"] - EPOCH0) < 5.0  # the file is dated by the recording, not 1970
    assert "Position" in info["names"] and "SpoolCmd" in info["names"]
    sensors = load_protocol("hydraulic").sensors
    recorded = [sensors.decode(bytes(m.data))["Position"] for m in read_messages(recording)
                if m.arbitration_id == sensors.frame_id]
    assert info["n"] == len(recorded)
    assert info["first"] == pytest.approx(recorded[0], abs=1e-6)


def test_cantools_decodes_the_exported_log(recording, tmp_path):
    out = tmp_path / "x.log"
    assert rig("export", str(recording), "--to", str(out)).returncode == 0
    res = subprocess.run([sys.executable, "-m", "cantools", "decode", str(dbc_path("hydraulic"))],
                         input=out.read_text(), capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr  # cantools' CLI in a process of its own, as a user runs it
    assert "HYD_Sensors(" in res.stdout and "Position:" in res.stdout and " m," in res.stdout


def test_export_refuses_what_it_cannot_write(recording, tmp_path):
    bad = rig_cli("export", str(recording), "--to", str(tmp_path / "x.pdf"))
    assert bad.returncode == 2 and "suffix" in bad.stderr
    missing = rig_cli("export", str(recording), "--to", str(tmp_path / "no" / "x.asc"))
    assert missing.returncode == 2 and "no folder" in missing.stderr
    (tmp_path / "y.asc").write_text("")
    exists = rig_cli("export", str(recording), "--to", str(tmp_path / "y.asc"))
    assert exists.returncode == 2 and "exists" in exists.stderr


def test_the_recording_carries_its_dbc_and_units(recording):
    from mcap.reader import make_reader
    import cantools
    with open(recording, "rb") as f:
        reader = make_reader(f)
        attachments = {a.name: a for a in reader.iter_attachments()}
        channels = {c.topic: c for c in reader.get_summary().channels.values()}
    db = cantools.database.load_string(attachments["hydraulic.dbc"].data.decode(), "dbc")
    assert {m.frame_id for m in db.messages} >= {0x181, 0x201}
    meta = channels["/can/hydraulic/HYD_Sensors"].metadata
    assert json.loads(meta["units"])["Position"] == "m" and meta["frame_id"] == "0x181"
    assert json.loads(channels["/can/hydraulic/HYD_Status"].metadata["value_tables"])["NmtState"]["5"] \
        == "Operational"
