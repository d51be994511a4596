"""``rig run DEVICE --cycle sync`` end to end in real time: bus, recorder, device and controller processes.

The controller configures the board by SDO (it boots device-clocked and is
switched to transmission type 1; each value read back), the SYNC producer node
(``rig sync``) sends SYNC at 1 kHz,
and the loop's tracking indices come out near the device-clocked cycle's in
lockstep over as many cycles; the recording replays bit-identically through
the controller, and the summary gives the SYNC jitter the board saw.  The
deterministic comparison (within 10 %, in fact sample for sample) is
tests/test_canopen_sync.py's lockstep one.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from rig import registry
from rig.sim.lockstep import run_lockstep
from rig.metrics import tracking_indices
from rig.realtime.conductor import Rig, RigSettings
from rig.sim.replay import read_frames, read_skipped, through_controller
from rig.realtime.summary import format_summary

pytestmark = pytest.mark.realtime
LAWS = {"hydraulic": "bc-td", "gyro": "rbf-bs", "electrostatic": "blf-of"}
SCENARIOS = {"hydraulic": "test2", "gyro": "sine", "electrostatic": "sine"}
SECONDS = 3.0


# the SYNC cycle is the subject, not the watchdog (tests/test_canopen_sync.py trips it on purpose):
# half a second rides out a stall of a loaded machine that 20 ms would turn into a fail-safe
WATCHDOG_MS = 500

def _run(tmp: Path, device: str, cycle: str):
    settings = RigSettings(device=device, law=LAWS[device], scenario=SCENARIOS[device],
                           duration_s=SECONDS, seed=0, watchdog_ms=WATCHDOG_MS,
                           path=tmp / f"{device}-{cycle}.mcap", bus_flags=(), cycle=cycle)
    return Rig(settings).run()


@pytest.fixture(scope="module", params=sorted(LAWS))
def runs(request, tmp_path_factory):
    tmp = tmp_path_factory.mktemp(request.param)
    return request.param, _run(tmp, request.param, "sync")


def test_sync_run_configures_the_board_and_reports_the_sync_jitter(runs) -> None:
    device, synced = runs
    assert synced.ok, synced.problems
    dev, ctl = synced.reports["device"], synced.reports["controller"]
    assert ctl["cycle"] == "sync" and not ctl["config_error"]
    assert ctl["sdo_readback"] == {"0x1017": 100, "0x2000": WATCHDOG_MS, "0x1800.2": 1}
    assert dev["cycle"] == "sync"
    # 3 s of SYNC at 1 kHz; half of it is a bound a loaded machine holds (the clock catches up)
    assert dev["sync"]["syncs"] > SECONDS * 500 and ctl["counters"]["sensor_ok"] > SECONDS * 500
    assert dev["counters"]["watchdog_trips"] == 0 and ctl["counters"]["heartbeat_timeouts"] == 0
    text = format_summary(synced)
    # the label column is as wide as the longest label present, and which rows are present
    # depends on the run (a stale-sample row only when samples were skipped)
    assert "SYNC jitter" in text and re.search(r"^SDO configuration +read back 0x1017=100", text, re.M)
    # every SYNC the board counted is in the recording
    frames = read_frames(synced.settings.path)
    assert sum(m.arbitration_id == 0x080 for m in frames) >= dev["counters"]["syncs"]


# After a host stall (tens of ms, every process) the producer catches up the SYNCs due, paced by
# the loop: sent in a burst they stepped the board on one held command, and 17 of 54 cases came
# out more than x5 off (gyroscope RMS_x up to 3.3 against 0.003; docs/canopen.md, "Host stalls
# and the SYNC catch-up"; tests/test_sync_divergence.py is the deterministic case).
def test_sync_run_tracks_as_the_device_clocked_cycle(runs) -> None:
    device, synced = runs
    ctl = synced.reports["controller"]
    ours = ctl["indices"]
    reference = run_lockstep(device, LAWS[device], SCENARIOS[device],
                             duration=ctl["counters"]["sensor_ok"] * registry.model_dt(device))
    theirs = tracking_indices(device, reference.t, reference.monitor, reference.commands,
                              skip=ctl["indices_skip"])
    assert ours.keys() == theirs.keys() and ours
    # A late cycle in real time holds a command one more ms (in either cycle). The means over
    # 3000 cycles (RMS, IMSC) moved by 1 to 15 % for it at load average 2 to 11, but the
    # electrostatic plate runs in slow motion (one ms is 7 ms of its time): there the RMS came
    # out x2.9 in one quiet run and x9.6 in a suite run with both cores busy.  A factor 20 says
    # the loop tracks: an open loop is x1000 off (the plate at rest against the 0.6 sine, RMS
    # about 0.4 against 0.00025); the exact agreement of the two cycles is
    # test_canopen_sync.py's, in lockstep.  IAPE and IMSE, a single worst sample and a square,
    # are not bounded here.
    for key in ours:
        if key.startswith(("RMS", "IMSC")):
            assert 0.05 <= ours[key] / theirs[key] <= 20.0, (key, ours[key], theirs[key])


def test_sync_run_replays_bit_identically(runs) -> None:
    device, synced = runs
    path = synced.settings.path
    result = through_controller(read_frames(path), device, LAWS[device], SCENARIOS[device],
                                skipped=read_skipped(path))
    assert result.bit_identical, result.first_difference
    assert result.pairs > SECONDS * 500


def test_sync_run_with_lost_syncs(tmp_path: Path) -> None:
    """Faults in the SYNC cycle: 2 % of SYNCs dropped; the loop runs on, the board counts fewer."""
    settings = RigSettings(device="hydraulic", law=LAWS["hydraulic"], scenario=SCENARIOS["hydraulic"],
                           duration_s=2.0, seed=0, watchdog_ms=WATCHDOG_MS, path=tmp_path / "lossy.mcap",
                           bus_flags=(), cycle="sync", sync_producer="node",
                           faults=("drop:ids=0x080,rate=0.02",))
    outcome = Rig(settings).run()
    assert outcome.ok, outcome.problems
    # the SYNC producer node (rig sync) counts what it sends; the faults act on what it sends too
    dev, producer = outcome.reports["device"], outcome.reports["sync"]
    dropped = sum(n for r in outcome.reports.values() for n in (r.get("faults_injected") or {}).values())
    assert dropped > 0
    # the board saw fewer SYNCs than were sent, a 2 ms gap for each lost one
    assert dev["counters"]["syncs"] <= producer["syncs_sent"] - dropped // 2
    assert dev["sync"]["gaps"] > 0 and dev["counters"]["watchdog_trips"] == 0
