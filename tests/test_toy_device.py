"""A fourth device from outside the package (examples/hilrig-example's DC motor board).

Nothing in rig/, firmware_sim/ or controllers/ names it: its DeviceSpec is loaded by
``module:attr`` path, and the processes ``rig run`` starts learn it from HILRIG_DEVICES.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from rig import devices, registry
from rig.sim.lockstep import run_lockstep
from rig.metrics import tracking_indices

EXAMPLE_SRC = Path(__file__).resolve().parents[1] / "examples" / "hilrig-example" / "src"
SPEC_PATH = "hilrig_example.motor:SPEC"


@pytest.fixture
def motor(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLE_SRC))
    monkeypatch.delenv(devices.ENV, raising=False)
    spec = devices.get(SPEC_PATH)
    yield spec
    devices.unregister(spec.name)


def test_spec_by_path_registers_the_name(motor):
    assert devices.get("motor") is motor
    assert "motor" in devices.names()
    assert os.environ[devices.ENV] == SPEC_PATH  # what child processes load
    assert registry.resolve("motor", None, None) == ("pi", "step")


def test_protocol_and_generated_eds(motor):
    from rig.nodes import od
    from rig.protocol import load_protocol
    proto = load_protocol("motor")
    assert (proto.node_id, proto.sensors.frame_id, proto.command.frame_id) == (4, 0x184, 0x204)
    assert load_protocol("motor", node_id=9).sensors.frame_id == 0x189
    dictionary = od.load_od("motor", 4)  # no EDS shipped: generated from the DBC
    assert int(dictionary[0x1018][2].default) == motor.product_code


@pytest.mark.parametrize("scenario", ["sine", "hold"])
def test_lockstep_pi_tracks(motor, scenario):
    r = run_lockstep("motor", scenario=scenario)
    idx = tracking_indices("motor", r.t, r.monitor, r.commands, skip=0.2)
    assert idx["IAPE"] < 2.0  # rad/s; the PI follows a 30 rad/s sine within ~0.5
    assert not r.firmware.faults and not r.firmware.fail_safe
    assert r.node.counters.sensor_crc_errors == 0 and r.firmware.counters.e2e_errors == 0


@pytest.mark.realtime
def test_rig_run_motor(motor, tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(EXAMPLE_SRC), os.environ.get("PYTHONPATH", "")])}
    env.pop(devices.ENV, None)  # the CLI learns the device from its argument alone
    out = subprocess.run([sys.executable, "-m", "rig.cli.main", "run", SPEC_PATH, "--duration", "1",
                          "--out", str(tmp_path), "--realtime", "off",
                          "--watchdog-ms", "500"],  # a loaded machine may stall a process beyond 20 ms
                         capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "hilrig run: motor, controller pi, scenario step" in out.stdout
    recordings = list(tmp_path.glob("motor-pi-step-*.mcap"))
    assert len(recordings) == 1
    from mcap.reader import make_reader
    with open(recordings[0], "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert any("motor" in t and "MOT_Sensors" in t for t in topics), topics
