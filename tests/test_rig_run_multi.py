"""Three boards on one bus: ``rig run hydraulic gyro electrostatic`` as a user runs it.

One bus server, one recorder, a device and a controller per board, one conductor. The
recording must hold every frame the bus carried, each board's sensor and command frames,
and replay bit-identically per board; the summary and ``--report`` have a section per board.
No timing bound: this machine is shared and loaded, so only counts that follow from the
run's length are checked, and those with a wide margin.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader

from conftest import rig_cli, timeout_scale
from rig.protocol import load_protocol
from rig.sim.replay import board_settings, read_frames, read_settings, read_skipped, through_controller

BOARDS = ("hydraulic", "gyro", "electrostatic")
SECONDS = 3.0
# 1 kHz for 3 s is 3000 sensor frames per board; a third of that survives any stall a loaded
# machine gives a SCHED_FIFO loop, yet no start-up alone reaches it
MIN_FRAMES = 1000


def rig(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rig.cli.main", *args], capture_output=True,
                          text=True, timeout=timeout * timeout_scale())


@pytest.fixture(scope="module")
def three(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("three")
    report = tmp / "report.json"
    # the recording is the subject, not the boards' reactions to a stall: on this shared machine
    # other runs' SCHED_FIFO loops stall ours for tens of ms, which trips a 20 ms watchdog or lets
    # the electrostatic plate touch its electrode (a latched fail-safe). The longest watchdog
    # (10 s) and the controller's recovery (ResetFault after 50 healthy periods) ride those out;
    # tests/test_killed_controller.py tests the 20 ms watchdog, test_robust_recovery.py recovery
    proc = rig("run", *BOARDS, "--duration", f"{SECONDS:g}", "--watchdog-ms", "10000",
               "--recover-after", "50", "--out", str(tmp), "--report", str(report), timeout=180.0)
    mcaps = list(tmp.glob("*.mcap"))
    return proc, (json.loads(report.read_text()) if report.exists() else None), mcaps


@pytest.mark.realtime
def test_the_run_ends_cleanly_with_one_recording_holding_every_frame(three):
    proc, report, mcaps = three
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert len(mcaps) == 1, mcaps
    on_bus = report["bus_stats"]["frames"]
    recorded = report["reports"]["recorder"]["frames_written"]
    assert on_bus == recorded, (on_bus, recorded)
    recorder_pid = str(report["pids"]["recorder"])
    assert report["bus_stats"]["rx_overruns_by_pid"].get(recorder_pid, 0) == 0
    topics: Counter = Counter()
    with open(mcaps[0], "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # closed cleanly: indexed
        attachments = {a.name for a in reader.iter_attachments()}
        for _schema, channel, _message in reader.iter_messages():
            topics[channel.topic] += 1
    assert topics["/can/raw"] == recorded
    for device in BOARDS:
        proto = load_protocol(device)
        assert topics[f"/can/{device}/{proto.sensors.name}"] > MIN_FRAMES, (device, topics)
        assert topics[f"/can/{device}/{proto.command.name}"] > MIN_FRAMES, (device, topics)
        assert any(device in name and name.endswith(".dbc") for name in attachments), attachments


@pytest.mark.realtime
def test_summary_and_report_have_a_section_per_board(three):
    proc, report, _ = three
    out = proc.stdout
    assert "3 boards on one bus" in out and "all recorded" in out, out
    for device in BOARDS:
        assert f"[{device}]" in out, out
        board = report["boards"][device]
        assert board["ticks"] > MIN_FRAMES and board["deadline_misses"] is not None
        assert board["indices"] and board["round_trip_us"]["p50"] is not None
        assert report["reports"][f"device {device}"]["counters"]["watchdog_trips"] == 0
    assert "rx overruns" in out and "CPU, % of one core" in out, out
    # every process of the run measured, the recorder among them at its SCHED_FIFO priority
    assert {"bus", "recorder", *(f"{r} {d}" for r in ("device", "controller") for d in BOARDS)} \
        <= set(report["cpu_percent"]), report["cpu_percent"]
    assert report["reports"]["recorder"]["realtime"]["fifo_priority"] or \
        report["reports"]["recorder"]["realtime"]["notes"]


@pytest.mark.realtime
def test_each_board_replays_bit_identically_and_a_board_must_be_named(three):
    _, report, mcaps = three
    path = mcaps[0]
    frames, settings = read_frames(path), read_settings(path)
    # a board that went fail-safe under a stall was recovered by the live controller's policy,
    # which the offline controller does not run: those boards' commands differ on purpose
    calm = [d for d in BOARDS if not report["reports"][f"device {d}"]["counters"]["emcy_sent"]]
    assert calm, "every board went fail-safe"
    for device in calm:
        s = board_settings(settings, device)
        result = through_controller(frames, device, s["controller"], s["scenario"],
                                    skipped=read_skipped(path, device))
        assert result.bit_identical, (device, result.pairs, result.differing, result.first_difference)
        assert result.pairs > MIN_FRAMES
    refused = rig("replay", str(path), "--through-controller")
    assert refused.returncode != 0
    assert "holds 3 boards (hydraulic, gyro, electrostatic): pick one with --device" in refused.stderr


@pytest.mark.realtime
def test_the_view_rebuilds_every_boards_controller(three):
    from rig.sim.replay import monitor_series
    _, _, mcaps = three
    devices = Counter(device for _t, device, _values in monitor_series(mcaps[0]))
    assert set(devices) == set(BOARDS) and min(devices.values()) > MIN_FRAMES, devices


@pytest.mark.parametrize("args, message", [
    (["--controller", "pi"], "--controller 'pi': with several devices name each board's"),
    (["--scenario", "nowhere=sine"], "--scenario: 'nowhere' is not a board of this run"),
    (["--view-save", "x.rrd"], "--view shows one board live"),
    (["--cycle", "sync", "--sync-producer", "controller"], "one SYNC producer per network"),
])
def test_an_option_naming_one_board_is_refused_before_anything_starts(tmp_path, args, message):
    proc = rig_cli("run", "hydraulic", "gyro", "--duration", "1", "--out", str(tmp_path), *args)
    assert proc.returncode != 0
    assert message in proc.stderr, proc.stderr
    assert not list(Path(tmp_path).glob("*.mcap"))


def test_a_board_named_twice_is_refused(tmp_path):
    proc = rig_cli("run", "gyro", "gyro", "--duration", "1", "--out", str(tmp_path))
    assert proc.returncode != 0 and "names one twice" in proc.stderr, proc.stderr
