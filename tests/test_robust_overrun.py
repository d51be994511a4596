"""A node that never reads, joined to a real ``rig run``: its full FIFO is its own overrun.

Finding 4 of issue 13: such a node stalls nothing.  The bus counts what it lost for its pid,
``rig run`` exits non-zero naming that pid, and the run's own nodes lose nothing: the recording
holds every frame the summary says crossed the bus.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import pytest

from conftest import ROOT, timeout_scale, wait_frames
from rig.protocol import load_protocol
from rig.recording.reader import read_messages

pytestmark = pytest.mark.realtime

# Waits on stdin until told the channel, then joins it with a 4 KiB receive FIFO (the kernel's
# smallest: ~120 frames, an MCU's receive buffer) and never reads it; exits when stdin closes.
# Importing first makes the join prompt once the run's frames flow, even on a loaded machine.
SILENT = r'''
import sys
from rig.bus.embedded import direct
from rig.bus.embedded.client import EmbeddedBus
direct.PIPE_SIZE = 4096
print("imported", flush=True)
bus = EmbeddedBus(sys.stdin.readline().strip(), timing="ideal", linger=0.3)
print("joined", flush=True)
sys.stdin.read()
'''
DURATION_S = 3.0  # ~6,000 frames at 2 kHz: fifty times what the silent node's FIFO holds


def test_rig_run_exits_non_zero_naming_the_node_that_never_reads(tmp_path):
    channel = f"ovr{os.getpid()}"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    silent = subprocess.Popen([sys.executable, "-c", SILENT], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, env=env)
    report = tmp_path / "report.json"
    run = None
    try:
        assert silent.stdout.readline() == "imported\n"
        # the subject is the overrun, not the watchdog: 500 ms rides out a loaded machine's stall
        run = subprocess.Popen(
            [sys.executable, "-m", "rig.cli.main", "run", "hydraulic", "--duration", str(DURATION_S),
             "--out", str(tmp_path / "run.mcap"), "--watchdog-ms", "500", "--report", str(report),
             "--channel", channel, "--bus-timing", "ideal"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
        # the device is up once its sensor frames cross the bus: join now, mid-run
        wait_frames(channel, load_protocol("hydraulic").sensors.frame_id, 10, "sensor",
                    timeout=60.0, watch=[run])
        silent.stdin.write(channel + "\n")
        silent.stdin.flush()
        assert silent.stdout.readline() == "joined\n"
        out, err = run.communicate(timeout=120 * timeout_scale())
    finally:
        if run is not None and run.poll() is None:
            run.kill()
            run.communicate()
        silent.stdin.close()
        silent.wait(30)

    assert run.returncode == 1, out + err
    overrun = [line for line in out.splitlines() if "receive overruns" in line]
    assert overrun and line_names_pid(overrun[0], silent.pid), out

    got = json.loads(report.read_text())
    bus = got["bus_stats"]
    by_pid = bus["rx_overruns_by_pid"]
    assert set(by_pid) == {str(silent.pid)}, by_pid  # no node of the run lost a frame
    assert 0 < by_pid[str(silent.pid)] == bus["errors"]["rx_overruns"]
    recorded = got["reports"]["recorder"]["frames_written"]
    assert bus["frames"] == recorded > 3000, (bus["frames"], recorded)
    assert len(list(read_messages(tmp_path / "run.mcap"))) == recorded
    assert "(all recorded)" in out
    # the device and the controller saw every frame of the other: no E2E counter gap
    assert got["reports"]["controller"]["counters"]["sensor_lost"] == 0
    assert got["reports"]["device"]["counters"]["e2e_lost"] == 0


def line_names_pid(line: str, pid: int) -> bool:
    return re.search(rf"\bpid {pid}\b", line) is not None
