"""The rig on a real Linux SocketCAN bus (vcan0), with can-utils beside it.

These run where a vcan interface exists: inside the QEMU guest of
.ci/vcan/run-in-guest.sh (the host's kernel here has no AF_CAN); elsewhere they
skip and say why.  ``.ci/vcan/run-group.sh`` runs them in the guest, and
tests/test_vcan_guest.py runs that from the host.

Each device gets its own ``rig run --interface socketcan --channel vcan0`` (in
turn: one vcan0 is one bus), with ``candump -L`` recording the same bus; a
recording's hydraulic frames, exported for can-utils, then drive
``rig control`` through ``canplayer``.  Waits scale by
``$HILRIG_TEST_TIMEOUT_SCALE`` (the guest sets 20: it is about 15x slower).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import pytest

from conftest import timeout_scale, wait_for
from rig.recording.node import KERNEL_QUEUE_BYTES

CHANNEL = os.environ.get("HILRIG_VCAN_CHANNEL", "vcan0")
DEVICES = ("hydraulic", "gyro", "electrostatic")
RUN_S = 3.0
MARKER_ID = 0x7FF  # no device's protocol uses it: candump's readiness frame, then ignored
LINE = re.compile(r"^\((\d+\.\d+)\) (\S+) ([0-9A-F]{3,8})#([0-9A-F]*)( [RT])?$")  # T/R: direction


def _vcan_missing() -> str | None:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (AttributeError, OSError) as exc:
        return f"no AF_CAN here ({exc}): run .ci/vcan/run-group.sh (a QEMU guest with vcan0)"
    if not Path(f"/sys/class/net/{CHANNEL}").exists():
        return f"no {CHANNEL}: sudo ip link add dev {CHANNEL} type vcan && sudo ip link set {CHANNEL} up"
    missing = [t for t in ("candump", "canplayer", "cansend") if shutil.which(t) is None]
    if missing:
        return f"can-utils missing ({', '.join(missing)}): apt-get install can-utils"
    return None


pytestmark = [pytest.mark.vcan, pytest.mark.skipif(_vcan_missing() is not None,
                                                   reason=str(_vcan_missing()))]


def _limit(seconds: float) -> float:
    """A generous host-speed bound on a subprocess, times the machine's factor."""
    return seconds * timeout_scale()


def _rig(*argv: str) -> list[str]:
    return [sys.executable, "-m", "rig.cli.main", *argv]


def read_dump(path: Path) -> list[tuple[float, int, bytes]]:
    """``candump -L`` lines as (timestamp, id, data), the readiness marker left out."""
    out = []
    for line in path.read_text().splitlines():
        m = LINE.match(line.strip())
        assert m, f"not a candump -L line: {line!r}"
        ident = int(m.group(3), 16)
        if ident != MARKER_ID:
            out.append((float(m.group(1)), ident, bytes.fromhex(m.group(4))))
    return out


class CanDump:
    """``candump -L CHANNEL`` into a file, ready once it has seen a marker frame."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.file = open(path, "w")
        # -r: the recorder's deep queue (SO_RCVBUFFORCE as root), so a stalled candump keeps all
        self.proc = subprocess.Popen(["candump", "-L", "-r", str(KERNEL_QUEUE_BYTES), CHANNEL],
                                     stdout=self.file,
                                     stderr=subprocess.PIPE, text=True)

        def seen() -> bool:  # sent again each poll: candump may not have bound its socket yet
            subprocess.run(["cansend", CHANNEL, f"{MARKER_ID:03X}#"], check=True, timeout=_limit(10))
            return f"{MARKER_ID:03X}#" in path.read_text()
        wait_for(seen, "candump to see the marker frame", timeout=10, watch=[self.proc], poll=1.0)

    def stop(self) -> list[tuple[float, int, bytes]]:
        self.proc.terminate()
        self.proc.wait(_limit(10))
        self.file.close()
        return read_dump(self.path)


@dataclass
class VcanRun:
    device: str
    proc: subprocess.CompletedProcess
    recording: Path
    report: dict
    dump: list[tuple[float, int, bytes]]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, VcanRun]:
    """One ``rig run DEVICE --interface socketcan --channel vcan0`` per device, one after another."""
    out: dict[str, VcanRun] = {}
    for device in DEVICES:
        folder = tmp_path_factory.mktemp(device)
        dump = CanDump(folder / "candump.log")
        try:
            # the run's own bound is its duration + 30 s (scaled); 120 s covers Python's
            # start-up of its four processes on a loaded host.  --realtime off: an emulated
            # guest cannot hold 1 kHz, and a SCHED_FIFO device always behind its ticks would
            # starve the recorder (its socket then drops frames).  --watchdog-ms 10000 (the
            # most): behind schedule, the device catches up at several ticks per controller
            # answer, so 20 ticks pass in a few ms of wall time (the host's tests keep 20)
            proc = subprocess.run(_rig("run", device, "--interface", "socketcan", "--channel", CHANNEL,
                                       "--realtime", "off", "--watchdog-ms", "10000",
                                       "--duration", str(RUN_S), "--out", str(folder / "run.mcap"),
                                       "--report", str(folder / "report.json")),
                                  capture_output=True, text=True, timeout=_limit(120))
        finally:
            frames = dump.stop()
        report_path = folder / "report.json"
        report = json.loads(report_path.read_text()) if report_path.exists() else {}
        out[device] = VcanRun(device, proc, folder / "run.mcap", report, frames)
    return out


# a tick this late (median) is a machine that cannot run the 1 kHz loop at all (the host's: ~30 us)
GUEST_LATE_US = 10_000.0


def _protocol(device: str):
    from rig.protocol import load_protocol
    return load_protocol(device)


@pytest.mark.parametrize("device", DEVICES)
def test_rig_run_on_vcan_prints_the_summary_and_exits_0(runs, device):
    run = runs[device]
    assert f"hilrig run: {device}" in run.proc.stdout, run.proc.stdout + run.proc.stderr
    late_us = (((run.report.get("reports") or {}).get("device") or {}).get("timing") or {}).get(
        "late_p50_us", 0.0)
    control_only = all("fail-safe" in p or "logs are kept" in p for p in run.report.get("problems", []))
    if run.proc.returncode != 0 and control_only and late_us > GUEST_LATE_US:
        # the emulated guest ran the device's ticks this late: the loop, not the bus, failed
        pytest.xfail(f"{device}: ticks {late_us / 1000:.0f} ms late (median) in the emulated guest; "
                     f"the board went fail-safe: {run.report.get('problems')}")
    assert run.proc.returncode == 0, f"rig run {device}:\n{run.proc.stdout}\n{run.proc.stderr}"
    assert re.search(rf"^recording +{re.escape(str(run.recording))}$", run.proc.stdout, re.M)
    assert run.report["problems"] == []


@pytest.mark.parametrize("device", DEVICES)
def test_the_recording_holds_every_frame_candump_saw(runs, device):
    from rig.sim.replay import read_frames
    run = runs[device]
    recorded = Counter((m.arbitration_id, bytes(m.data)) for m in read_frames(run.recording))
    on_bus = Counter((ident, data) for _t, ident, data in run.dump)
    assert on_bus.total() > 100, f"candump saw only {on_bus.total()} frames"
    # the same frames, nothing lost, nothing added (two senders' frames stamped within
    # microseconds on two CPUs may reach two sockets in either order)
    assert recorded == on_bus
    assert run.report["reports"]["recorder"]["frames_written"] == on_bus.total()
    assert run.report["reports"]["recorder"]["kernel_drops"] == 0


@pytest.mark.parametrize("device", DEVICES)
def test_recorded_timestamps_are_the_kernels(runs, device):
    """SocketCAN stamps a frame once in the kernel: the recorder's and candump's agree."""
    from rig.sim.replay import read_frames
    run = runs[device]
    recorded = sorted(m.timestamp for m in read_frames(run.recording))
    dumped = sorted(t for t, _i, _d in run.dump)
    assert len(recorded) == len(dumped)
    worst = max(abs(a - b) for a, b in zip(recorded, dumped))
    assert worst < 2e-6, f"recorder and candump timestamps differ by up to {worst * 1e6:.1f} us"


@pytest.mark.parametrize("device", DEVICES)
def test_candump_sees_the_rigs_frames(runs, device):
    p = _protocol(device)
    seen = {ident for _t, ident, _d in runs[device].dump}
    assert {p.sensors.frame_id, p.command.frame_id, p.heartbeat.frame_id} <= seen
    if device == "hydraulic":
        assert {0x181, 0x201} <= seen


@pytest.mark.parametrize("device", DEVICES)
def test_the_recording_replays_through_the_controller_bit_identically(runs, device):
    run = runs[device]
    assert run.recording.is_file()
    proc = subprocess.run(_rig("replay", str(run.recording), "--through-controller"),
                          capture_output=True, text=True, timeout=_limit(60))
    # on a difference, what the live controller did with the sensor frames (which of them a replay
    # cannot know: lost at its socket, taken as stale), for the next run in the guest to tell
    live = ((run.report.get("reports") or {}).get("controller") or {})
    counters = {k: v for k, v in (live.get("counters") or {}).items() if k.startswith("sensor") or k == "bad_frames"}
    assert proc.returncode == 0, (proc.stdout + proc.stderr + f"\nlive controller: {counters}, "
                                  f"{len(live.get('skipped_timestamps') or ())} skip timestamps")
    assert "bit-identical to the recording" in proc.stdout
    answered = int(re.search(r"sensor frames answered: (\d+)", proc.stdout).group(1))
    assert answered > 0


def test_canplayer_of_an_exported_log_drives_the_controller(runs, tmp_path):
    """``rig export --to x.log`` of the device's frames, played by canplayer, gets commands back."""
    from rig.registry import side_ids
    device = "hydraulic"
    exported = tmp_path / "run.log"
    proc = subprocess.run(_rig("export", str(runs[device].recording), "--to", str(exported),
                               "--channel", CHANNEL), capture_output=True, text=True, timeout=_limit(60))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    device_ids = side_ids(device)["device"]
    lines = [line for line in exported.read_text().splitlines()
             if (m := LINE.match(line)) and int(m.group(3), 16) in device_ids]
    assert lines and all(f" {CHANNEL} " in line for line in lines)
    played = tmp_path / "device.log"
    played.write_text("\n".join(lines) + "\n")

    dump = CanDump(tmp_path / "candump.log")
    player = None
    try:
        controller = subprocess.Popen(_rig("control", device, "--interface", "socketcan",
                                           "--channel", CHANNEL, "--duration", "2",
                                           "--report", str(tmp_path / "controller.json")),
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        # played in a loop: however long the controller takes to start, it meets the frames
        player = subprocess.Popen(["canplayer", "-I", str(played), "-l", "i"],
                                  stderr=subprocess.PIPE, text=True)
        log, _ = controller.communicate(timeout=_limit(60))
    finally:
        if player is not None:
            player.terminate()
            player.wait(_limit(10))
        frames = dump.stop()
    assert controller.returncode == 0, log
    report = json.loads((tmp_path / "controller.json").read_text())
    assert report["counters"]["sensor_ok"] > 0 and report["counters"]["commands_sent"] > 0
    command_id = _protocol(device).command.frame_id
    assert command_id not in {int(LINE.match(line).group(3), 16) for line in lines}
    commands = [f for f in frames if f[1] == command_id]
    assert len(commands) == report["counters"]["commands_sent"] > 0, log
