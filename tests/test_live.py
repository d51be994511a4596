"""``rig run --view``: the live node streams a running rig to Rerun (here: to files).

One short real-time ``rig run hydraulic`` streams to an ``.rrd`` file sink;
another streams over gRPC to a headless ``rerun --serve-grpc`` on 127.0.0.1
that saves what it receives.  The live entities must carry the entity paths
of ``rig view``, decimated row counts, and tracking values equal to the
offline replay of the recorded run.
"""

from __future__ import annotations

import shutil
import signal
import socket
import subprocess
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest

from rig.viewing.live import ensure_viewer, next_due, viewer_url
from rig.realtime.conductor import Rig, RigSettings
from rig.sim.replay import monitor_series, read_frames
from rig.viewing.view import display

rr_chunk = pytest.importorskip("rerun.chunk")
SECONDS = 2.0
SENSOR_ID, COMMAND_ID = 0x181, 0x201


# the view is the subject, not the watchdog: 500 ms rides out a stall of a loaded machine


def _run(tmp: Path, **view) -> object:
    settings = RigSettings(device="hydraulic", law="bc-td", scenario="test2", duration_s=SECONDS,
                           seed=0, watchdog_ms=500, path=tmp / "run.mcap", bus_flags=(), **view)
    return Rig(settings).run()


def _columns(rrd: Path) -> dict[str, dict[int, float]]:
    """entity -> {epoch_ns: value} of every scalar series in ``rrd``."""
    out: dict[str, dict[int, float]] = defaultdict(dict)
    for chunk in rr_chunk.RrdReader(str(rrd)).stream():
        batch = chunk.to_record_batch()
        if "Scalars:scalars" not in batch.schema.names:
            continue
        times = batch.column("epoch").cast("int64").to_pylist()
        for t, v in zip(times, batch.column("Scalars:scalars").to_pylist()):
            out[chunk.entity_path][t] = v[0]
    return out


def _rows(rrd: Path) -> Counter:
    rows: Counter = Counter()
    for chunk in rr_chunk.RrdReader(str(rrd)).stream():
        if not chunk.is_static:  # the legends' styles
            rows[chunk.entity_path] += chunk.num_rows
    return rows


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("live")
    rrd = tmp / "live.rrd"
    return tmp, rrd, _run(tmp, view_save=rrd)


def test_live_rrd_has_the_view_entities_and_layout(saved):
    tmp, rrd, outcome = saved
    assert outcome.ok, outcome.problems
    rows = _rows(rrd)
    for entity in ("/signals/hydraulic/HYD_Sensors/Position", "/signals/hydraulic/HYD_Sensors/P1",
                   "/signals/hydraulic/HYD_Command/SpoolCmd", "/signals/hydraulic/HYD_Status/FaultBits",
                   "/signals/hydraulic/HYD_Heartbeat/NmtState", "/tracking/hydraulic/reference",
                   "/tracking/hydraulic/measured", "/tracking/hydraulic/error", "/health/bus/bus_load",
                   "/health/hydraulic/round_trip_p99_us", "/inputs/hydraulic/SpoolCmd",
                   "/state/hydraulic/Enable", "/internals/hydraulic/v_hat", "/events"):
        assert rows[entity] > 0, entity
    assert not any(e.endswith(("/CRC", "/Counter")) for e in rows)  # hidden, not streamed live
    assert len(rr_chunk.RrdReader(str(rrd)).blueprints()) == 1
    live = outcome.reports["live"]
    assert {e: rows[e] for e in live["rows"]} == live["rows"]  # what it sent is what the file holds
    assert live["frames_seen"] == outcome.reports["recorder"]["frames_written"]


def test_live_rows_are_decimated_to_200_hz(saved):
    tmp, rrd, outcome = saved
    frames = read_frames(outcome.settings.path)
    rows = _rows(rrd)
    for fid, msg in ((SENSOR_ID, "HYD_Sensors/Position"), (COMMAND_ID, "HYD_Command/SpoolCmd")):
        times = [int(round(m.timestamp * 1e9)) for m in frames if m.arbitration_id == fid]
        assert len(times) > 1500  # the full rate is in the MCAP ...
        # ... 200 Hz live: as many rows as the rule keeps of these bus times (a host stall's gap
        # keeps fewer than span x 200), give or take the frames before the view joined
        kept, due = 0, None
        for t in times:
            if due is None or t >= due:
                kept, due = kept + 1, next_due(t if due is None else due, t, int(1e9 / 200))
        live = rows[f"/signals/hydraulic/{msg}"]
        assert abs(live - kept) <= 3, (live, kept)
        assert live <= (times[-1] - times[0]) * 200e-9 + 3
    status = sum(m.arbitration_id == 0x281 for m in frames)
    assert rows["/signals/hydraulic/HYD_Status/FaultBits"] == status  # 10 Hz frames: all of them


def test_live_tracking_equals_the_offline_replay(saved):
    tmp, rrd, outcome = saved
    live = _columns(rrd)
    # the live node steps the law on every sensor frame; a loaded machine makes the controller
    # skip stale ones, so compare with the replay that answers every frame as well
    offline = {t: v for t, _, v in monitor_series(outcome.settings.path, honour_skips=False)}
    ref = live["/tracking/hydraulic/reference"]
    common = sorted(set(ref) & set(offline))
    assert len(common) >= len(ref) - 5 and len(common) > 300  # the replay stops at the last command
    axis = display("hydraulic").axes[0]  # the view shows mm and um
    for key, q in zip(("reference", "measured", "error"), (axis.reference, axis.measured, axis.error)):
        got = np.array([live[f"/tracking/hydraulic/{key}"][t] for t in common])
        want = np.array([offline[t][key] for t in common]) * q.scale
        np.testing.assert_array_equal(got, want)
    assert np.ptp(got) > 0  # a moving reference, not a constant


def test_live_node_cpu_is_small(saved):
    tmp, rrd, outcome = saved
    live = outcome.reports["live"]
    frames = read_frames(outcome.settings.path)
    traffic_s = frames[-1].timestamp - frames[0].timestamp
    share = live["cpu_stream_s"] / traffic_s  # an upper bound: it also ran before and after
    print(f"live node: {live['cpu_s']:.2f} s CPU in all (imports too), {live['cpu_stream_s']:.2f} s "
          f"streaming = {share:.1%} of one core over {traffic_s:.1f} s of traffic, "
          f"{live['cpu_stream_s'] / live['frames_seen'] * 1e6:.0f} us per frame "
          f"({live['frames_seen']} frames)")
    # The live node must keep up with 1 kHz traffic and leave the rig's processes a core: under
    # half a core. CPU time is the node's own, so a neighbour's load does not add to it (it only
    # stretches the wall clock); the per-frame cost itself is a figure to measure, not a verdict.
    assert share < 0.5


def test_view_without_a_display_stops_the_run_cleanly(tmp_path, monkeypatch):
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(name, raising=False)
    port = _free_port()
    monkeypatch.setattr("rig.viewing.live.DEFAULT_PORT", port)
    outcome = _run(tmp_path, view=True)
    assert any("no display for the Rerun viewer" in p for p in outcome.problems), outcome.problems
    assert "device" not in outcome.reports  # nothing was driven without the asked-for view


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_listening(port: int, timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            time.sleep(0.1)
    raise AssertionError(f"rerun --serve-grpc did not listen on 127.0.0.1:{port}")


@pytest.mark.skipif(shutil.which("rerun") is None, reason="no rerun binary")
def test_streams_to_a_running_grpc_viewer(tmp_path):
    port = _free_port()
    rrd = tmp_path / "served.rrd"
    server = subprocess.Popen(["rerun", "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port),
                               "--save", str(rrd)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_listening(port)
        url, started = ensure_viewer(port, timeout=15.0)  # finds it: starts nothing
        assert url == viewer_url(port) and started is None
        outcome = _run(tmp_path, view_url=url)
        assert outcome.ok, outcome.problems
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(15)
    rows = _rows(rrd)
    sent = outcome.reports["live"]["rows"]
    assert sent["/signals/hydraulic/HYD_Sensors/Position"] > 300
    assert {e: rows[e] for e in sent} == sent
