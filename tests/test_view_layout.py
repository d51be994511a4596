"""The Rerun layout: every plotted series names its unit, every view has data, the viewer draws
each view (screenshots), two runs on one plot, old recordings with two clocks, Rerun's own MCAP
import as the README says."""

from __future__ import annotations

import shutil
import subprocess
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from rig.sim.lockstep import run_lockstep
from rig.protocol import load_protocol
from rig.recording import McapRecorder, SignalDecoders
from rig.recording.node import e2e_checker
from rig.recording.timing import PassiveTiming
from rig.sim.replay import monitor_series
from rig.viewing.view import _load, build_rrd, contents_of, layout

rr = pytest.importorskip("rerun")
rr_chunk = pytest.importorskip("rerun.chunk")
DEVICES = ("hydraulic", "gyro", "electrostatic")
EPOCH0 = 1_797_000_000_000_000_000  # a run's start on the epoch clock (2026)
UNIT = r"\[[^\]]+\]$"


def lockstep_recording(path: Path, device: str, law: str | None = None, *, duration: float = 1.5,
                       epoch: bool = True, seed: int = 0) -> Path:
    """A closed-loop run in lockstep recorded as ``rig run`` does: frames, settings, timing windows.

    ``epoch=False``: the frames carry monotonic timestamps (as older recordings did) while the
    events stay on the epoch clock.
    """
    run = run_lockstep(device, law, seed=seed, ticks=int(duration * 1000), keep_frames=True)  # 1 ms ticks
    proto = load_protocol(device)
    decoders = SignalDecoders.for_devices({device: proto.node_id})
    timing = PassiveTiming(decoders.ids("sensors"), decoders.ids("command"), e2e_check=e2e_checker(decoders))
    frame0 = EPOCH0 if epoch else 5_000_000_000_000  # 5000 s of uptime
    with McapRecorder(path, decoders=decoders) as rec:
        rec.write_event("settings", "run settings", source="rig run", time_ns=EPOCH0 - 300_000_000,
                        detail={"device": device, "controller": run.law, "scenario": run.scenario,
                                "seed": seed, "faults": [], "watchdog_ms": 20})
        window_end = frame0 + 500_000_000
        for msg in run.frames:
            t = frame0 + int(round(msg.timestamp * 1e9))
            if t >= window_end:
                for row in timing.window(t):
                    rec.write_timing(row, time_ns=t)
                window_end = t + 500_000_000
            timing.observe(t, msg.arbitration_id, bytes(msg.data), dlc=msg.dlc)
            rec.write_frame(msg, timestamp_ns=t)
        end = frame0 + int(round(run.frames[-1].timestamp * 1e9))
        for row in timing.run(end):
            rec.write_timing(row, time_ns=end)
        rec.write_event("stop", "end of run", source="rig run", time_ns=EPOCH0 + (end - frame0) + 1000)
    return path


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("view")
    return {d: lockstep_recording(tmp / f"{d}.mcap", d) for d in DEVICES}


def _static_names(rrd: Path) -> dict[str, str]:
    """entity -> the legend name its SeriesLines / SeriesPoints style gives."""
    names: dict[str, str] = {}
    for chunk in rr_chunk.RrdReader(str(rrd)).stream():
        if not chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        for col in batch.schema.names:
            if col.endswith(":names"):
                value = batch.column(col).to_pylist()[0]
                names[chunk.entity_path] = value[0] if isinstance(value, list) else value
    return names


def _blueprint_of(rrd: Path, mcaps, **kw):
    """The layout ``build_rrd`` wrote, rebuilt from the same inputs (the .rrd keeps it opaque)."""
    from rig.viewing.view import internal_quantity

    loaded = [_load(m, monitor_series(m)) for m in mcaps]
    devices = {}
    for ld in loaded:
        for device in ld.roles:
            trk = ld.series[f"/tracking/{device}"]
            devices[device] = {"tracked": True, "sensors": ld.roles[device]["sensors"],
                               "internals": {k for k in trk.values if internal_quantity(device, k)}}
    span = (0.0, max((ld.t_end - ld.t0) / 1e9 for ld in loaded))
    return layout(devices, kw.get("runs", ("",)), active=kw.get("active"), time_range=span), span


@pytest.mark.parametrize("device", DEVICES)
def test_every_plotted_series_names_its_unit(tmp_path, recordings, device):
    mcap = recordings[device]
    rrd = tmp_path / "x.rrd"
    build_rrd(mcap, rrd, monitor=monitor_series(mcap))
    names = _static_names(rrd)
    bp, _span = _blueprint_of(rrd, [mcap])
    plotted = [e for view, entities in contents_of(bp) for e in entities
               if not e.endswith("/**") and not view.startswith(("events", "summary"))]
    assert plotted
    present = [e for e in plotted if e in names]
    # every plotted entity that has data has a legend name that ends in [unit]
    assert present and all(__import__("re").search(UNIT, names[e]) for e in present), \
        {e: names[e] for e in present}
    assert not [e for e in present if "law units" in names[e]], "a monitor value without a known unit"


def _view_rows(rrd: Path, bp, span) -> dict[str, int]:
    """Rows with a value per view of the blueprint, in the shown time range (Rerun's dataframe API)."""
    out: dict[str, int] = {}
    with rr.server.Server(datasets={"run": [str(rrd)]}) as server:
        ds = server.client().get_dataset("run")
        for view, entities in contents_of(bp):
            exprs = list(entities)
            # the summary is static: no row on a timeline
            static = view.startswith("summary")
            table = ds.filter_contents(exprs).reader(index=None if static else "time").to_arrow_table()
            if static or view.startswith("events"):  # a log shows its rows before the first frame too
                inside = np.ones(table.num_rows, bool)
            else:
                t = np.asarray(table.column("time").cast("int64").to_numpy(zero_copy_only=False)) / 1e9
                inside = (t >= span[0] - 1e-9) & (t <= span[1] + 1e-9)
            data_cols = [c for c in table.column_names
                         if c.endswith((":Scalars:scalars", ":StateChange:state", ":TextLog:text",
                                        ":TextDocument:text"))]
            n = 0
            for c in data_cols:
                col = table.column(c)
                valid = ~np.asarray(col.is_null().to_numpy(zero_copy_only=False))
                n += int(np.count_nonzero(valid & inside))
            out[view] = n
    return out


pytestmark_rerun = pytest.mark.skipif(shutil.which("rerun") is None, reason="no rerun binary")


@pytest.mark.parametrize("device", DEVICES)
def test_every_view_has_data_in_the_shown_time_range(tmp_path, recordings, device):
    pytest.importorskip("datafusion", reason="Rerun's dataframe API needs datafusion (rerun-sdk[catalog])")
    mcap = recordings[device]
    rrd = tmp_path / "x.rrd"
    build_rrd(mcap, rrd, monitor=monitor_series(mcap))
    bp, span = _blueprint_of(rrd, [mcap])
    rows = _view_rows(rrd, bp, span)
    empty = [v for v, n in rows.items() if n == 0]
    assert not empty, f"views without data in {span}: {empty}"


def test_two_runs_share_the_plots_aligned_on_their_start(tmp_path, recordings):
    a = recordings["hydraulic"]
    b = lockstep_recording(tmp_path / "b.mcap", "hydraulic", "pi", epoch=False)  # monotonic frames
    rrd = tmp_path / "ab.rrd"
    rows = build_rrd([a, b], rrd, monitor=[monitor_series(a), monitor_series(b)])
    assert rows["/runs/bc-td/tracking/hydraulic/measured"] > 0 and rows["/runs/pi/tracking/hydraulic/measured"] > 0
    names = _static_names(rrd)
    assert names["/runs/pi/tracking/hydraulic/measured"] == "y = x_p measured (pi) [mm]"
    bp, _ = _blueprint_of(rrd, [a, b], runs=("/runs/bc-td", "/runs/pi"))
    views = dict(contents_of(bp))
    plot = views["piston position: reference and measured [mm]"]
    assert {"/runs/bc-td/tracking/hydraulic/measured", "/runs/pi/tracking/hydraulic/measured"} <= set(plot)
    # both runs start at time 0 and last as long as they ran, whatever their frames' clock
    for run in ("bc-td", "pi"):
        ld = _load(a if run == "bc-td" else b, None)
        assert ld.t0 <= min(ld.series["/signals/hydraulic/HYD_Sensors"].times)
        assert 1.4 < (ld.t_end - ld.t0) / 1e9 < 1.6  # a 1.5 s lockstep run


def test_two_clocks_are_aligned_on_the_first_frame(tmp_path):
    """Frames on the monotonic clock, events on the epoch clock: the run lasts what it ran."""
    mcap = lockstep_recording(tmp_path / "old.mcap", "gyro", epoch=False)
    ld = _load(mcap, None)
    assert 1.4 < (ld.t_end - ld.t0) / 1e9 < 1.6
    times = [t for t, _k, _text in ld.events]
    assert all(abs(t - ld.t0) / 1e9 < 5 for t in times), "an event more than 5 s from the run"
    assert ld.epoch0 is not None and abs(ld.epoch0 - EPOCH0) < 10**9


@pytest.mark.skipif(shutil.which("rerun") is None, reason="no rerun binary")
def test_rerun_own_mcap_import_shows_messages_not_plots(tmp_path, recordings):
    """What README says of ``rerun x.mcap``: each decoded channel is an entity holding the
    protobuf message as one struct column (the signals as its fields), the raw frames
    likewise, and no Scalars: the viewer plots nothing from it."""
    mcap = recordings["hydraulic"]
    rrd = tmp_path / "c.rrd"
    subprocess.run(["rerun", "mcap", "convert", str(mcap), "-o", str(rrd)], check=True,
                   capture_output=True, timeout=120)
    entities: Counter = Counter()
    columns: set[str] = set()
    for chunk in rr_chunk.RrdReader(str(rrd)).stream():
        entities[chunk.entity_path] += chunk.num_rows
        columns |= set(chunk.to_record_batch().schema.names)
    assert entities["/can/hydraulic/HYD_Sensors"] > 0 and entities["/can/raw"] > 0
    assert any(c.endswith(":message") for c in columns)
    assert not any(":Scalars:" in c for c in columns), "Rerun's import now logs scalars: update README"


SHOT = (1200, 750)  # smaller than rig view's default window: less software rendering, every view legible


@pytest.fixture(scope="module")
def viewer():
    """One headless viewer for every screenshot of the module: it starts once."""
    from rig.viewing.screenshot import HeadlessViewer, missing

    reason = missing()
    if reason:
        pytest.skip(reason)
    with HeadlessViewer(SHOT) as v:
        yield v


@pytest.mark.screenshot
@pytest.mark.slow
@pytest.mark.parametrize("device", DEVICES)
def test_the_viewer_draws_every_view(tmp_path, recordings, viewer, device):
    """The real viewer, drawn in software: every view of the device tab and of the internals
    tab has data in the shown range and is drawn with something on it."""
    from rig.viewing.screenshot import blank_views, ink

    pytest.importorskip("datafusion", reason="Rerun's dataframe API needs datafusion (rerun-sdk[catalog])")
    for tab in (device, f"{device} internals"):
        # a recording of its own name per tab: a recording ID the viewer has not shown (one it has
        # would take a new viewer, HeadlessViewer.screenshot)
        mcap = shutil.copy(recordings[device], tmp_path / f"{tab}.mcap")
        rrd = tmp_path / f"{tab}.rrd"
        build_rrd(mcap, rrd, monitor=monitor_series(mcap), active=tab, tooltips=False)
        bp, span = _blueprint_of(rrd, [mcap], active=tab)
        rows = _view_rows(rrd, bp, span)
        assert not [v for v, n in rows.items() if n == 0], rows
        png = viewer.screenshot(rrd, tmp_path / f"{tab}.png")
        assert not blank_views(png, bp, SHOT), ink(png, bp, SHOT)


@pytest.mark.screenshot
@pytest.mark.slow
def test_a_view_drawn_empty_is_named(tmp_path, recordings, viewer):
    """The check that can fail: the same screenshot with one view's plot area painted over in its
    background colour is told apart, and that view alone is named."""
    from PIL import Image

    from rig.viewing.screenshot import blank_views, content_box, view_regions

    pytest.importorskip("datafusion", reason="Rerun's dataframe API needs datafusion (rerun-sdk[catalog])")
    mcap = shutil.copy(recordings["hydraulic"], tmp_path / "painted.mcap")  # a new recording ID
    rrd = tmp_path / "hydraulic.rrd"
    build_rrd(mcap, rrd, monitor=monitor_series(mcap), active="hydraulic", tooltips=False)
    bp, _span = _blueprint_of(rrd, [mcap], active="hydraulic")
    png = viewer.screenshot(rrd, tmp_path / "shot.png")
    assert not blank_views(png, bp, SHOT)
    name, kind, rect = next(v for v in view_regions(bp, SHOT) if v[1] == "TimeSeriesView")
    img = Image.open(png).convert("RGB")
    scale = img.width / SHOT[0]
    box = tuple(int(round(v * scale)) for v in content_box(kind, rect))
    img.paste(img.getpixel((box[0] + 1, box[1] + 1)), box)  # the plot's own background
    img.save(tmp_path / "painted.png")
    assert blank_views(tmp_path / "painted.png", bp, SHOT) == [name]


@pytest.mark.screenshot
@pytest.mark.slow
def test_rig_view_screenshot_as_a_user_runs_it(tmp_path, recordings):
    """``rig view x.mcap --screenshot x.png`` in its own process: a picture of every view, drawn."""
    import sys

    from rig.viewing.screenshot import SIZE, blank_views, ink, missing

    reason = missing()
    if reason:
        pytest.skip(reason)
    pytest.importorskip("datafusion", reason="Rerun's dataframe API needs datafusion (rerun-sdk[catalog])")
    mcap, png = recordings["gyro"], tmp_path / "x.png"
    done = subprocess.run([sys.executable, "-m", "rig.cli.main", "view", str(mcap), "--screenshot", str(png)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"screenshot -> {png}" in done.stdout
    rrd = tmp_path / "gyro.rrd"  # the same layout, to know where each view is
    build_rrd(mcap, rrd, monitor=monitor_series(mcap), tooltips=False)
    bp, _span = _blueprint_of(rrd, [mcap])
    assert not blank_views(png, bp, SIZE), ink(png, bp, SIZE)


@pytest.mark.screenshot
@pytest.mark.slow
def test_a_recording_shown_again_gets_a_new_viewer(tmp_path, recordings, viewer):
    """The viewer merges a file into what it keeps of a recording ID it showed (its events twice,
    the first file's layout): the same ID again is shown by a new viewer, alone."""
    from rig.viewing.screenshot import blank_views, ink

    pytest.importorskip("datafusion", reason="Rerun's dataframe API needs datafusion (rerun-sdk[catalog])")
    mcap = shutil.copy(recordings["gyro"], tmp_path / "again.mcap")
    shots = []
    for tab in ("gyro", "gyro internals"):  # two files, one recording ID
        rrd = tmp_path / f"{tab}.rrd"
        build_rrd(mcap, rrd, monitor=monitor_series(mcap), active=tab, tooltips=False)
        before = viewer.pid
        png = viewer.screenshot(rrd, tmp_path / f"{tab}.png")
        shots.append(viewer.pid != before)
        bp, _span = _blueprint_of(rrd, [mcap], active=tab)
        assert not blank_views(png, bp, SHOT), ink(png, bp, SHOT)
    assert shots == [False, True]
