"""``rig record`` on a real SocketCAN bus rides out a stall: the kernel's socket queue holds it.

The recorder is stopped (SIGSTOP, a stand-in for a machine that does not schedule it, or a
slow chunk flush) while another node sends a burst; the kernel queues the burst on the
recorder's socket.  Python's default-sized buffer holds about 550 classic frames (768 bytes of
skb memory each in 425,984 bytes); the recorder asks for ``KERNEL_QUEUE_BYTES`` and must keep
the whole burst, and count no kernel drops.  Runs in the QEMU guest (.ci/vcan/run-group.sh).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess

import can
import pytest

from conftest import timeout_scale, wait_for

from test_vcan_rig import CHANNEL, _rig, _vcan_missing

pytestmark = [pytest.mark.vcan, pytest.mark.skipif(_vcan_missing() is not None,
                                                   reason=str(_vcan_missing()))]

BURST = 5_000  # 9x the default queue; 3.8 MB of skbs, far under KERNEL_QUEUE_BYTES


def test_the_recorder_keeps_a_burst_sent_while_it_is_stopped(tmp_path):
    out, report = tmp_path / "stall.mcap", tmp_path / "stall.json"
    proc = subprocess.Popen(_rig("record", "--interface", "socketcan", "--channel", CHANNEL,
                                 "--out", str(out), "--report", str(report), "--quiet",
                                 "--devices", "hydraulic"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    tx = can.Bus(interface="socketcan", channel=CHANNEL)
    try:
        # the file has its header once the bus is open and the queue deepened
        wait_for(lambda: out.exists() and out.stat().st_size > 0, "rig record to open its file",
                 timeout=60, watch=[proc], poll=0.2)
        os.kill(proc.pid, signal.SIGSTOP)
        try:
            for i in range(BURST):
                tx.send(can.Message(arbitration_id=0x123, data=i.to_bytes(4, "little"),
                                    is_extended_id=False))
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        wait_for(lambda: _frames_in(out) == BURST, "the recorder to write the whole burst",
                 timeout=60, watch=[proc], poll=0.5)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60 * timeout_scale())
    finally:
        tx.shutdown()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr
    summary = json.loads(report.read_text())
    assert summary["kernel_drops"] == 0
    assert summary["frames_written"] == BURST
    assert "kernel drops    0" in stdout
    from rig.sim.replay import read_frames
    assert [int.from_bytes(m.data, "little") for m in read_frames(out)] == list(range(BURST))


def _frames_in(path) -> int:
    """Raw frames in the recording so far (it is flushed every 100 ms while it runs)."""
    from rig.recording import Truncation, read_messages
    return sum(1 for _ in read_messages(path, truncation=Truncation.STOP))
