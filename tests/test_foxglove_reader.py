"""A rig recording read as Foxglove reads it: @mcap/core, @mcap/support, protobufjs, in node.

tests/foxglove/read_mcap.mjs opens the file with Foxglove's MCAP reader (indexed, WASM zstd)
and decodes every protobuf channel from the schema's FileDescriptorSet with protobufjs; this
file checks what it printed against what the python side reads from the same recording.
``npm ci --prefix tests/foxglove`` installs the packages (.ci/run does when npm exists).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from conftest import timeout_scale
from rig.sim.lockstep import run_lockstep
from rig.realtime.conductor import Rig, RigSettings
from rig.protocol import load_database
from rig.recording import McapRecorder
from rig.recording.reader import read_messages
from rig.recording.schemas import proto_identifier
from rig.recording.signals import SignalDecoders
from rig.recording.topics import RAW_TOPIC

FOXGLOVE = Path(__file__).parent / "foxglove"
NODE = shutil.which("node")
pytestmark = [
    pytest.mark.skipif(NODE is None, reason="foxglove: node is not on PATH"),
    pytest.mark.skipif(not (FOXGLOVE / "node_modules").is_dir(),
                       reason="foxglove: tests/foxglove/node_modules missing "
                              "(npm ci --prefix tests/foxglove)"),
]
DURATION_S = 1.0


def utc_date(epoch_s: float) -> str:
    return datetime.fromtimestamp(epoch_s, timezone.utc).date().isoformat()


def read_as_foxglove(path: Path) -> dict[str, Any]:
    done = subprocess.run([NODE, str(FOXGLOVE / "read_mcap.mjs"), str(path)],
                          capture_output=True, text=True, timeout=120 * timeout_scale())
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


class Recorded:
    """A recording, what Foxglove's libraries printed for it, and the dates around its making."""

    def __init__(self, path: Path, dates: set[str], wall_s: float) -> None:
        self.path = path
        self.dates = dates          # the UTC dates the run began and ended on
        self.wall_s = wall_s
        self.foxglove = read_as_foxglove(path)


@pytest.fixture(scope="module")
def rig_run(tmp_path_factory) -> Recorded:
    path = tmp_path_factory.mktemp("foxglove") / "hydraulic.mcap"
    began = time.time()
    # the recording is the subject, not the watchdog: 500 ms rides out a stall of a loaded machine
    outcome = Rig(RigSettings(device="hydraulic", law="bc-td", scenario="test2",
                              duration_s=DURATION_S, seed=0, watchdog_ms=500, path=path,
                              bus_flags=())).run()
    assert outcome.ok, outcome.problems
    return Recorded(path, {utc_date(began), utc_date(time.time())}, outcome.wall_s)


def lockstep_recording(path: Path) -> Recorded:
    """A lockstep run's frames at today's epoch times, written by the recorder's writer."""
    run = run_lockstep("hydraulic", "bc-td", "test2", duration=0.3, keep_frames=True)
    began = time.time()
    with McapRecorder(path, decoders=SignalDecoders.for_devices({"hydraulic": 1})) as rec:
        for m in run.frames:
            m.timestamp += began
            rec.write_frame(m)
    return Recorded(path, {utc_date(began), utc_date(time.time())}, time.time() - began)


@pytest.fixture(scope="module", params=[
    pytest.param("rig run", marks=pytest.mark.realtime), "lockstep"])
def read_back(request, tmp_path_factory) -> Recorded:
    if request.param == "rig run":
        return request.getfixturevalue("rig_run")
    return lockstep_recording(tmp_path_factory.mktemp("foxglove") / "lockstep.mcap")


def python_summary(path: Path) -> Any:
    with open(path, "rb") as f:
        return make_reader(f).get_summary()


@pytest.mark.realtime
def test_foxglove_dates_the_recording_today_over_the_runs_duration(rig_run):
    stats = rig_run.foxglove["statistics"]
    assert stats is not None, "no summary statistics: Foxglove would have to scan the file"
    assert rig_run.foxglove["compressions"] == ["zstd"]  # decompressed with Foxglove's WASM zstd
    start_ns, end_ns = int(stats["messageStartTime"]), int(stats["messageEndTime"])
    # epoch times, not 1970 or time since boot: the dates are the run's
    assert stats["start"][:10] in rig_run.dates and stats["end"][:10] in rig_run.dates
    iso_start = datetime.fromisoformat(stats["start"].replace("Z", "+00:00")).timestamp()
    assert iso_start == pytest.approx(start_ns / 1e9, abs=1e-3)  # the ISO date is the ms of the ns
    py = python_summary(rig_run.path).statistics
    assert (start_ns, end_ns, int(stats["messageCount"])) == \
        (py.message_start_time, py.message_end_time, py.message_count)
    # the recording spans the control run (DURATION_S of frames) within the run's wall time
    assert DURATION_S <= (end_ns - start_ns) / 1e9 <= rig_run.wall_s


@pytest.mark.realtime
def test_foxglove_sees_every_channel_with_units_and_the_dbc_attachment(rig_run):
    fox = rig_run.foxglove
    summary = python_summary(rig_run.path)
    assert set(fox["channels"]) == {c.topic for c in summary.channels.values()}
    for topic, ch in fox["channels"].items():
        assert (ch["messageEncoding"], ch["schemaEncoding"]) == ("protobuf", "protobuf"), topic
        assert ch["firstError"] is None, (topic, ch["firstError"])  # the schema parses
    sensors = fox["channels"]["/can/hydraulic/HYD_Sensors"]
    assert sensors["schemaName"] == "hilrig.signals.hydraulic.HYD_Sensors"
    assert json.loads(sensors["metadata"]["units"])["Position"] == "m"
    assert sensors["metadata"]["frame_id"] == "0x181" and sensors["metadata"]["dbc"] == "hydraulic.dbc"
    assert {"name": "hydraulic.dbc", "mediaType": "application/x-dbc"}.items() <= \
        fox["attachments"][0].items()
    assert [a["name"] for a in fox["attachments"]] == ["hydraulic.dbc"]
    assert "hilrig" in fox["metadata"]


def test_foxglove_reads_and_decodes_every_message(read_back):
    fox = read_back.foxglove
    assert fox["readError"] is None
    assert fox["messagesRead"] == int(fox["statistics"]["messageCount"]) > 500
    for topic, ch in fox["channels"].items():
        assert ch["messages"] == int(ch["summaryMessageCount"] or 0), topic
        assert ch["failures"] == 0, (topic, ch["firstError"])
    assert fox["channels"]["/can/hydraulic/HYD_Sensors"]["messages"] > 200
    assert utc_date(int(fox["firstLogTime"]) / 1e9) in read_back.dates


def test_foxglove_decodes_the_signals_cantools_decodes(read_back):
    fox = read_back.foxglove
    frames = list(read_messages(read_back.path))
    raw = fox["channels"][RAW_TOPIC]
    for end, frame in (("first", frames[0]), ("last", frames[-1])):
        got = raw[end]
        assert got is not None, f"no {end} raw frame decoded"
        assert (got["arbitration_id"], got["data"]) == (frame.arbitration_id, bytes(frame.data).hex())
        # python-can's float seconds keep the epoch ns to within a microsecond
        assert abs(int(got["timestamp_ns"]) - frame.timestamp * 1e9) < 1e3
    compared = 0
    for topic, ch in fox["channels"].items():
        meta = ch["metadata"]
        if "frame_id" not in meta or ch["messages"] == 0:
            continue
        db = load_database(meta["device"])
        frame_id = int(meta["frame_id"], 16)
        ours = [m for m in frames if m.arbitration_id == frame_id]
        for end, frame in (("first", ours[0]), ("last", ours[-1])):
            want = {proto_identifier(k): float(v) for k, v in
                    db.decode_message(frame_id, bytes(frame.data), decode_choices=False).items()}
            assert ch[end] == pytest.approx(want, rel=1e-12), (topic, end)
            compared += 1
    assert compared >= 8  # sensors, command, status, heartbeat: first and last of each
