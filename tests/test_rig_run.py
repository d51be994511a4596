"""The rig end to end in real time: bus, recorder, device and controller as separate processes.

Each device runs 2 s of wall time through ``rig run``; the recording must hold
every frame that crossed the bus, read back with the mcap package, decode with
the DBC, convert to Rerun, and replay bit-identically through the controller.
"""

from __future__ import annotations

import shutil
import subprocess
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader

from conftest import timeout_scale, wait_for, wait_frames
from rig.realtime.conductor import Rig, RigSettings
from rig.protocol import load_database, load_protocol
from rig.recording.reader import read_messages
from rig.sim.replay import read_frames, read_skipped, through_controller
from rig.realtime.summary import format_summary

rr_chunk = pytest.importorskip("rerun.chunk")
LAWS = {"hydraulic": "bc-td", "gyro": "rbf-bs", "electrostatic": "blf-of"}
SCENARIOS = {"hydraulic": "test2", "gyro": "sine", "electrostatic": "sine"}


# the recording and the view are the subject, not the watchdog: 500 ms rides out a stall of a
# loaded machine (tests/test_killed_controller.py and test_robust_stall.py test the 20 ms one)


def run_rig(tmp_path: Path, device: str, seconds: float = 2.0, **extra):
    settings = RigSettings(device=device, law=LAWS[device], scenario=SCENARIOS[device],
                           duration_s=seconds, seed=0, watchdog_ms=500,
                           path=tmp_path / f"{device}.mcap", bus_flags=(), **extra)
    return Rig(settings).run()


@pytest.fixture(scope="module", params=sorted(LAWS))
def run(request, tmp_path_factory):
    tmp = tmp_path_factory.mktemp(request.param)
    return request.param, run_rig(tmp, request.param)


def test_run_ends_cleanly_with_every_frame_recorded(run):
    device, outcome = run
    assert outcome.ok, outcome.problems
    on_bus = outcome.bus_stats["frames"]
    recorded = outcome.reports["recorder"]["frames_written"]
    assert on_bus == recorded > 3000  # sensors + commands at 1 kHz for 2 s, heartbeats, status
    assert len(list(read_messages(outcome.settings.path))) == recorded
    summary = format_summary(outcome)
    assert "all recorded" in summary and "IAPE" in summary and "round trip" in summary


def test_indices_and_timing_in_reports(run):
    device, outcome = run
    ctl, dev = outcome.reports["controller"], outcome.reports["device"]
    assert ctl["counters"]["sensor_ok"] > 1500
    assert ctl["indices"]["IAPE" if device != "gyro" else "IAPE_x"] > 0
    assert dev["timing"]["ticks"] >= ctl["counters"]["sensor_ok"]  # one sensor frame per tick at most
    # the median tick less than one period late: the device keeps its 1 ms pace at all. Holds
    # under load: the device runs SCHED_FIFO where permitted (a fair-scheduled neighbour cannot
    # delay it), and a sleeper woken under the fair scheduler is placed ahead of a busy loop;
    # the lateness figures themselves are bench_rig's
    assert dev["timing"]["late_p50_us"] < 1000


def test_mcap_reads_back_with_mcap_and_decodes_with_the_dbc(run):
    device, outcome = run
    db = load_database(device)
    sensors = load_protocol(device).sensors
    topics: Counter = Counter()
    with open(outcome.settings.path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # closed cleanly: indexed
        for _schema, channel, _message in reader.iter_messages():
            topics[channel.topic] += 1
    assert topics["/can/raw"] == outcome.reports["recorder"]["frames_written"]
    assert topics[f"/can/{device}/{sensors.name}"] > 1500 and topics["/rig/events"] >= 3
    decoded = [db.decode_message(m.arbitration_id, bytes(m.data))
               for m in read_messages(outcome.settings.path) if m.arbitration_id == sensors.frame_id]
    assert len(decoded) == topics[f"/can/{device}/{sensors.name}"]
    assert set(decoded[0]) == set(sensors.signal_names)


def test_replay_through_the_same_controller_is_bit_identical(run):
    device, outcome = run
    result = through_controller(read_frames(outcome.settings.path), device, LAWS[device],
                                SCENARIOS[device], skipped=read_skipped(outcome.settings.path))
    assert result.bit_identical, (result.pairs, result.differing, result.missing, result.first_difference)
    assert result.pairs > 1500


def test_view_builds_an_rrd_with_tracking(run, tmp_path):
    from rig.sim.replay import monitor_series
    from rig.viewing.view import build_rrd
    device, outcome = run
    rrd = tmp_path / "x.rrd"
    written = build_rrd(outcome.settings.path, rrd, monitor=monitor_series(outcome.settings.path))
    rows: Counter = Counter()
    for chunk in rr_chunk.RrdReader(str(rrd)).stream():
        if not chunk.is_static:  # the legends' styles are not rows on a timeline
            rows[chunk.entity_path] += chunk.num_rows
    sensors = load_protocol(device).sensors
    first = sensors.signal_names[-1]
    assert rows[f"/signals/{device}/{sensors.name}/{first}"] > 1500
    axis = "_x" if device == "gyro" else ""
    n = outcome.reports["controller"]["counters"]["sensor_ok"]
    assert rows[f"/tracking/{device}/reference{axis}"] == rows[f"/tracking/{device}/error{axis}"] >= n - 1
    assert {k: rows[k] for k in written} == written


@pytest.mark.skipif(shutil.which("rerun") is None, reason="the rerun binary (rerun-sdk) is not on PATH")
def test_rerun_mcap_convert_yields_the_decoded_fields(run, tmp_path):
    device, outcome = run
    sensors = load_protocol(device).sensors
    rrd = tmp_path / "c.rrd"
    subprocess.run(["rerun", "mcap", "convert", str(outcome.settings.path), "-o", str(rrd)],
                   check=True, capture_output=True, timeout=120)
    fields: set[str] = set()
    for chunk in rr_chunk.RrdReader(str(rrd)).stream():
        if chunk.entity_path == f"/can/{device}/{sensors.name}":
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                if name.endswith(":message"):
                    fields |= {f.name for f in batch.schema.field(name).type.value_type}
    assert set(sensors.signal_names) <= fields


def test_a_process_that_dies_stops_the_run_and_is_named(tmp_path):
    """kill -9 of the device mid-run: the others are stopped, the summary says which and why."""
    import os
    import signal
    import threading

    settings = RigSettings(device="gyro", law="rbf-bs", scenario="sine", duration_s=120.0, seed=0,
                           watchdog_ms=20, path=tmp_path / "died.mcap", bus_flags=())
    rig = Rig(settings)
    box: dict = {}
    runner = threading.Thread(target=lambda: box.update(outcome=rig.run()))
    runner.start()
    try:
        wait_for(lambda: any(c.name == "controller" for c in rig.children), "the run's controller", 60.0)
        wait_frames(_run_channel(rig), load_protocol("gyro").command.frame_id, 1000, "gyro command")
        device = next(c for c in rig.children if c.name == "device")
        os.kill(device.pid, signal.SIGKILL)
        runner.join(60 * timeout_scale())
        # the controller alone would go on for 120 s: an end within 60 s is the run seeing the death
        assert not runner.is_alive(), "the run did not stop when the device died"
    finally:
        for child in rig.children:
            child.stop()
        runner.join()
    outcome = box["outcome"]
    assert any("device" in p and "SIGKILL" in p for p in outcome.problems), outcome.problems
    assert all(not c.alive() for c in rig.children)
    assert len(list(read_messages(settings.path))) > 1000  # what was recorded stays readable


def _run_channel(rig: Rig) -> str:
    """The channel of an embedded-bus run (its own, or the default)."""
    import os
    flags = list(rig.bus_flags)
    return flags[flags.index("--channel") + 1] if "--channel" in flags else os.environ.get("CAN_CHANNEL", "rig0")


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_signal_to_rig_run_stops_every_part(tmp_path, sig, monkeypatch):
    import os
    import signal
    import sys

    import psutil

    run_dir = tmp_path / "rt"
    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(run_dir))  # its bus, private, seen from here
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli.main", "run", "hydraulic",
                             "--duration", "60", "--out", str(tmp_path)], env=dict(os.environ),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    parent = psutil.Process(proc.pid)
    # bus, recorder, device, controller
    kids = wait_for(lambda: k if len(k := parent.children(recursive=True)) >= 4 else None,
                    "the run's four processes", 60.0, watch=[proc], poll=0.2)
    # every part past its start-up: the controller's commands are on the bus
    sock = wait_for(lambda: next(run_dir.glob("*.sock"), None), "the run's bus socket", 60.0, watch=[proc])
    wait_frames(sock.stem, load_protocol("hydraulic").command.frame_id, 100, "hydraulic command",
                watch=[proc])
    proc.send_signal(getattr(signal, sig))
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode != 0
    assert ("SIGTERM" if sig == "SIGTERM" else "Ctrl-C") in out
    gone, alive = psutil.wait_procs(kids, timeout=10)
    assert not alive, f"left running: {[p.pid for p in alive]}"
    assert list(tmp_path.glob("*.mcap")), "no recording"


def test_cpu_latency_reaches_device_and_controller(tmp_path):
    """``rig run --cpu-latency 0`` asks for the PM QoS target in both real-time processes."""
    outcome = run_rig(tmp_path, "hydraulic", seconds=0.5, cpu_latency_us=0)
    assert outcome.ok, outcome.problems
    for name in ("device", "controller"):
        granted = outcome.reports[name]["realtime"]
        assert "CPU latency target 0 us" in granted or \
            "CPU latency target not permitted" in granted, granted
