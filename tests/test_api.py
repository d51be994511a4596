"""The Python API: ``with Rig(device, controller=...) as rig: rig.run(seconds)``."""

from __future__ import annotations

import pytest

from rig import Rig
from rig.errors import ConfigError
from rig.recording.reader import read_messages


class HoldCentre:
    """A user's law object: spool centred, reference at 55 mm."""

    def reset(self) -> None:
        self.calls = 0

    def step(self, sensors, k):
        self.calls += 1
        self._m = {"r": 0.055, "e": sensors["Position"] - 0.055, "u": 0.0}
        return {"SpoolCmd": 0.0}

    def monitor(self):
        return dict(self._m)


def test_lockstep_run_gives_summary_indices_and_recording(tmp_path):
    with Rig("hydraulic", out=tmp_path) as rig:
        result = rig.run(seconds=1.5)
    assert result.mode == "lockstep" and result.law == "bc-td" and result.scenario == "test2"
    assert result.indices["IAPE"] < 2e-3  # m: the paper's law within 2 mm on test 2
    assert not result.fail_safe and result.e2e_errors == 0 and result.deadline_misses == 0
    assert "tracking" in result.summary and "E2E at controller" in result.summary
    assert result.recording is not None and result.recording.exists()
    frames = sum(1 for _ in read_messages(result.recording))
    assert frames == result.outcome.bus_stats["frames"]


def test_same_seed_same_result():
    a = Rig("gyro", seed=3).run(seconds=0.5)
    b = Rig("gyro", seed=3).run(seconds=0.5)
    assert a.indices == b.indices


def test_controller_object(tmp_path):
    law = HoldCentre()
    result = Rig("hydraulic", controller=law, scenario="test1").run(seconds=0.5)
    assert result.law == "HoldCentre" and law.calls > 400
    assert "IAPE" in result.indices


def test_faults_show_in_the_counters():
    result = Rig("hydraulic", controller="pi", faults=["drop:ids=0x201,rate=0.5"], seed=1).run(seconds=0.5)
    assert result.counters["device"]["e2e_lost"] > 0


def test_object_controller_needs_lockstep():
    with pytest.raises(ConfigError, match="lockstep"):
        Rig("hydraulic", controller=HoldCentre(), realtime=True)


@pytest.mark.realtime
def test_realtime_run(tmp_path):
    result = Rig("hydraulic", controller="pi", realtime=True, out=tmp_path, watchdog_ms=500).run(seconds=1)
    assert result.mode == "realtime" and result.recording.exists()
    assert "IAPE" in result.indices and result.summary.startswith("hilrig run: hydraulic")
