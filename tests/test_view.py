"""``rig view``: the .rrd holds the expected entities and rows; Rerun's own MCAP import."""

from __future__ import annotations

import shutil
import subprocess
from collections import Counter
from pathlib import Path

import can
import cantools
import pytest

from rig.recording import McapRecorder, SignalDecoders
from rig.viewing.view import build_rrd

rr_chunk = pytest.importorskip("rerun.chunk")
DBC = Path(__file__).resolve().parents[1] / "firmware_sim" / "hydraulic" / "hydraulic.dbc"
T0 = 1_700_000_000_000_000_000
WINDOW_NS = 1_000_000_000


def _recording(path: Path, n_sensor: int, n_status: int) -> None:
    db = cantools.database.load_file(str(DBC))
    with McapRecorder(path, decoders=SignalDecoders.from_dbc("hydraulic", DBC)) as rec:
        for k in range(n_sensor):
            t = T0 + k * 1_000_000
            sensors = db.encode_message(0x181, {"CRC": 0, "Counter": k % 15, "Position": 0.05,
                                                "P1": 1e6 + (k % 100) * 1000, "P2": 2e6})
            command = db.encode_message(0x201, {"CRC": 0, "Counter": k % 15, "Enable": 1,
                                                "ResetFault": 0, "SpoolCmd": 0.001 * (k % 500)})
            rec.write_frame(can.Message(arbitration_id=0x181, data=sensors, is_extended_id=False),
                            timestamp_ns=t)
            rec.write_frame(can.Message(arbitration_id=0x201, data=command, is_extended_id=False),
                            timestamp_ns=t + 300_000)
            if k < n_status:
                rec.write_frame(can.Message(arbitration_id=0x281, data=bytes(7),
                                            is_extended_id=False), timestamp_ns=t + 500_000)
        rec.write_event("fault", "end stop", source="hydraulic", time_ns=T0 + 5)
        for w in range(3):
            window = {"window_start_ns": T0 + w * WINDOW_NS, "window_end_ns": T0 + (w + 1) * WINDOW_NS}
            rec.write_timing({"scope": "window", "device": "", "frames": 100 + w,
                              "bus_load": 0.2, **window}, time_ns=T0 + (w + 1) * WINDOW_NS)
            rec.write_timing({"scope": "window", "device": "hydraulic",
                              "round_trip_p99_us": 300.0 + w, **window}, time_ns=T0 + (w + 1) * WINDOW_NS)


def _rows(rrd: Path) -> Counter:
    """Rows on the timelines per entity (the static legend styles left out)."""
    rows: Counter = Counter()
    for chunk in rr_chunk.RrdReader(str(rrd)).stream():
        if not chunk.is_static:
            rows[chunk.entity_path] += chunk.num_rows
    return rows


@pytest.mark.parametrize("n_sensor,n_status", [(50, 5), pytest.param(20_000, 200, marks=pytest.mark.slow)])
def test_rrd_holds_entities_and_row_counts(tmp_path, n_sensor, n_status):
    mcap = tmp_path / "run.mcap"
    _recording(mcap, n_sensor, n_status)
    monitor = [(T0 + k * 1_000_000, "hydraulic", {"reference": 0.01 * k, "measured": 0.05})
               for k in range(n_sensor)]
    rrd = tmp_path / "run.rrd"
    written = build_rrd(mcap, rrd, monitor=monitor)
    rows = _rows(rrd)
    for sig in ("Position", "P1", "P2", "CRC", "Counter"):
        assert rows[f"/signals/hydraulic/HYD_Sensors/{sig}"] == n_sensor
    assert rows["/signals/hydraulic/HYD_Command/SpoolCmd"] == n_sensor
    assert rows["/signals/hydraulic/HYD_Status/FaultBits"] == n_status
    for key in ("reference", "measured", "error"):
        assert rows[f"/tracking/hydraulic/{key}"] == n_sensor
    assert rows["/inputs/hydraulic/SpoolCmd"] == n_sensor
    assert rows["/state/hydraulic/Enable"] == 1  # a lane holds the changes only
    # loop health is recomputed from the raw frames in 0.5 s windows (the recorded windows are not used)
    windows = n_sensor // 500
    assert windows - 1 <= rows["/health/bus/bus_load"] <= windows
    assert windows - 1 <= rows["/health/hydraulic/round_trip_p99_us"] <= windows
    assert rows["/events"] == 1
    assert {k: rows[k] for k in written} == written
    blueprints = rr_chunk.RrdReader(str(rrd)).blueprints()
    assert len(blueprints) == 1


def test_without_monitor_no_tracking(tmp_path):
    mcap = tmp_path / "m.mcap"
    _recording(mcap, 10, 1)
    build_rrd(mcap, tmp_path / "m.rrd")
    rows = _rows(tmp_path / "m.rrd")
    assert not any(k.startswith("/tracking") for k in rows)
    assert rows["/signals/hydraulic/HYD_Sensors/Position"] == 10


@pytest.mark.skipif(shutil.which("rerun") is None, reason="no rerun binary")
def test_rerun_mcap_convert_decodes_the_protobuf_signals(tmp_path):
    mcap = tmp_path / "c.mcap"
    _recording(mcap, 40, 2)
    rrd = tmp_path / "c.rrd"
    subprocess.run(["rerun", "mcap", "convert", str(mcap), "-o", str(rrd)], check=True,
                   capture_output=True, timeout=60)
    fields: set[str] = set()
    rows: Counter = Counter()
    for chunk in rr_chunk.RrdReader(str(rrd)).stream():
        if chunk.entity_path != "/can/hydraulic/HYD_Sensors":
            continue
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name.endswith(":message"):
                rows["messages"] += chunk.num_rows
                fields |= {f.name for f in batch.schema.field(name).type.value_type}
                values = batch.column(name).to_pylist()
                p1 = [v[0]["P1"] for v in values if v]
                assert p1 and all(1e6 <= x < 1.1e6 for x in p1)
    assert {"Position", "P1", "P2"} <= fields
    assert rows["messages"] == 40
