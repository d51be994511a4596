"""The rig's round trip on a real Linux vcan, beside python-can's own ping-pong on it.

Run inside the QEMU guest (``.ci/vcan/run-group.sh --bench``): it needs a vcan
interface.  In the same run on the same bus:

* ping-pong: two python-can socketcan processes; one echoes each ping; the
  round trip by the kernel's stamps of the ping and the pong (and, beside it,
  perf_counter_ns around send and receive in the pinging process), half of the
  pings before the rig's run and half after;
* rig: ``rig run hydraulic --interface socketcan`` (four processes); its round
  trip is sensor frame -> the command answering it, by the kernel's timestamps
  of both frames (the recorder's figure), and the device's deadline misses.

The guest is software-emulated (TCG): absolute figures mean nothing, only the
rig / ping-pong ratio does.

usage: python3 bench/bench_vcan.py [--pings N] [--duration S] [--channel vcan0]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

from rig.metrics import percentiles_us  # noqa: E402

PING, PONG, BYE = 0x100, 0x101, 0x1FF


def pong(channel: str) -> int:
    import can
    with can.Bus(interface="socketcan", channel=channel) as bus:
        bus.set_filters([{"can_id": PING, "can_mask": 0x7FF}, {"can_id": BYE, "can_mask": 0x7FF}])
        print("ready", flush=True)
        while (m := bus.recv(60.0)) is not None and m.arbitration_id != BYE:
            bus.send(can.Message(arbitration_id=PONG, data=m.data, is_extended_id=False))
    return 0


def ping_pong(channel: str, n: int) -> tuple[np.ndarray, np.ndarray, int]:
    """``n`` pings through an echoing child process: round trips (us) by the kernel's stamps
    (ping on the bus -> pong on the bus, as the rig's figure), by perf_counter_ns around
    send and receive, and the lost ones."""
    import can
    child = subprocess.Popen([sys.executable, __file__, "--pong", channel], stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "ready", "pong process did not start"
    kernel, user, lost = [], [], 0
    with can.Bus(interface="socketcan", channel=channel, receive_own_messages=True) as bus:
        bus.set_filters([{"can_id": PONG, "can_mask": 0x7FF}, {"can_id": PING, "can_mask": 0x7FF}])
        for i in range(n):
            data = i.to_bytes(4, "little") + b"\xaa\x55\x00\xff"
            t0 = time.perf_counter_ns()
            bus.send(can.Message(arbitration_id=PING, data=data, is_extended_id=False))
            t_ping = None
            while True:
                m = bus.recv(5.0)
                if m is None:
                    lost += 1
                    break
                if bytes(m.data) != data:
                    continue
                if m.arbitration_id == PING:
                    t_ping = m.timestamp  # our own frame, as the bus carried it
                elif t_ping is not None:
                    user.append((time.perf_counter_ns() - t0) / 1000)
                    kernel.append((m.timestamp - t_ping) * 1e6)
                    break
        bus.send(can.Message(arbitration_id=BYE, data=b"", is_extended_id=False))
    child.wait(60)
    return np.asarray(kernel), np.asarray(user), lost


def rig_run(channel: str, duration: float, folder: Path) -> dict:
    report = folder / "report.json"
    proc = subprocess.run([sys.executable, "-m", "rig.cli.main", "run", "hydraulic", "--interface", "socketcan",
                           "--channel", channel, "--realtime", "off", "--watchdog-ms", "10000",
                           "--duration", str(duration),
                           "--out", str(folder / "run.mcap"), "--report", str(report)],
                          capture_output=True, text=True)
    if not report.exists():
        raise SystemExit(f"rig run wrote no report (exit {proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    data = json.loads(report.read_text())
    data["exit"] = proc.returncode
    return data


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pings", type=int, default=2000)
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--pong", metavar="CHANNEL", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.pong:
        return pong(args.pong)
    # ping-pong before and after the rig's run: the guest's speed drifts with the host's load
    half = args.pings // 2
    k1, u1, lost1 = ping_pong(args.channel, half)
    with tempfile.TemporaryDirectory() as tmp:
        run = rig_run(args.channel, args.duration, Path(tmp))
    k2, u2, lost2 = ping_pong(args.channel, args.pings - half)
    rtt, user, lost = np.concatenate([k1, k2]), np.concatenate([u1, u2]), lost1 + lost2
    reports = run["reports"]
    rec = next(r for r in reports["recorder"]["timing"] if r.get("device") == "hydraulic")
    dev = reports["device"]
    ticks = dev["counters"]["ticks"]
    misses = dev["counters"]["deadline_misses"]
    pp = dict(zip(("p50", "p99", "max"), percentiles_us(rtt, (50, 99, 100))))
    rig = {"p50": rec["round_trip_p50_us"], "p99": rec["round_trip_p99_us"], "max": rec["round_trip_max_us"]}
    print("vcan in a QEMU guest (software emulation): absolute times mean nothing; only the ratio does")
    print("| contestant | round trip p50 us | p99 us | max us | n | deadline misses |")
    print("|---|---|---|---|---|---|")
    up = dict(zip(("p50", "p99", "max"), percentiles_us(user, (50, 99, 100))))
    print(f"| python-can ping-pong (2 processes), ping->pong (kernel stamps) | {pp['p50']:.0f} "
          f"| {pp['p99']:.0f} | {pp['max']:.0f} | {rtt.size} ({lost} lost) | - |")
    print(f"| the same, send->receive in the pinger (perf_counter) | {up['p50']:.0f} | {up['p99']:.0f} "
          f"| {up['max']:.0f} | {user.size} | - |")
    print(f"| rig run hydraulic, sensor->command (kernel stamps) | {rig['p50']:.0f} | {rig['p99']:.0f} "
          f"| {rig['max']:.0f} | {rec['command_frames']} commands / {rec['sensor_frames']} sensor frames "
          f"| {misses} of {ticks} ticks |")
    print(f"| ratio rig / ping-pong | x{rig['p50'] / pp['p50']:.2f} | x{rig['p99'] / pp['p99']:.2f} "
          f"| x{rig['max'] / pp['max']:.2f} | | |")
    t = dev["timing"]
    print(f"device tick lateness p50 {t['late_p50_us']:.0f} us, p99 {t['late_p99_us']:.0f} us "
          f"({t['overruns']} ticks a period or more late); rig run exit {run['exit']}, "
          f"problems: {run['problems'] or 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
