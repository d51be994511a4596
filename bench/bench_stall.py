"""The stall of issue 13: SIGSTOP of the controller of a real ``rig run`` for 200 ms, then SIGCONT.

    python bench/bench_stall.py [--rounds 7] [--duration 4] [--stall-ms 200] [--watchdog-ms 20] [--short]

Each round starts ``rig run hydraulic --duration D --watchdog-ms W --report R`` on a channel
of its own, waits until ``--commands`` commands crossed the bus (bus statistics), stops the
controller (SIGSTOP) for ``--stall-ms``, continues it (SIGCONT) and lets the run end.  From
the MCAP recording's bus timestamps (no wall clock is compared with a bus clock):

- stall on the bus: the longest gap between two commands (the controller stopped);
- trip: from the last command before that gap to the first EMCY with the watchdog fault
  code after it (the device going fail-safe), and that minus the watchdog in ticks (1 ms);
  device ticks: the device's ticks over the same span (its sensor frames, the EMCY's tick's too);
- after CONT: for each command in the 50 ms after the gap, its bus time minus the newest
  sensor frame's before it (the sample it can answer, plus the controller's compute);

and from the controller's report the oldest sample age it answered (its own bus-age check,
the whole run, so an upper bound on after-CONT), with ``rig run``'s exit code and its line
naming the trip.  Goals per round: fail-safe within watchdog + 1 tick (in time from the last
command, and in the device's ticks); no answered sample older than 1 ms; a non-zero exit
naming the trip.  ``--check``: exit 1 when one is not met.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common as bc  # noqa: E402
from rig.bus.embedded.client import stats  # noqa: E402
from rig.errors import BusError  # noqa: E402
from rig.realtime.processes import rig_argv  # noqa: E402
from rig.protocol import load_protocol  # noqa: E402
from rig.recording.reader import read_messages  # noqa: E402
from rig.states import FaultCode  # noqa: E402

DEVICE = "hydraulic"
TICK_MS = 1.0  # the device's period
MAX_AGE_US = 1000.0  # the controller answers no sample older than one period
AFTER_S = 0.05  # the window after SIGCONT whose commands are looked at
TRIP_TEXT = "watchdog tripped"


def controller_pid(run: subprocess.Popen, timeout: float = 60.0) -> int:
    """The pid of ``rig run``'s controller child (``rig control ...``)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for child in psutil.Process(run.pid).children():
            try:
                if "control" in child.cmdline()[3:4]:  # [python, -m, rig.cli.main, control, ...]
                    return child.pid
            except psutil.NoSuchProcess:
                pass
        if run.poll() is not None:
            break
        time.sleep(0.05)
    raise SystemExit(f"stall: no controller process of rig run (pid {run.pid})")


def wait_commands(run: subprocess.Popen, channel: str, n: int, timeout: float = 60.0) -> None:
    """Until ``n`` commands crossed the bus: the controller answers the device."""
    key = f"0x{load_protocol(DEVICE).command.frame_id:03X}"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if run.poll() is not None:
            raise SystemExit(f"stall: rig run ended before {n} commands (exit {run.returncode})")
        try:
            if stats(channel, timeout=1.0)["per_id"].get(key, 0) >= n:
                return
        except BusError:
            pass  # not serving yet
        time.sleep(0.05)
    raise SystemExit(f"stall: {n} commands not on the bus within {timeout:.0f} s")


def measure(path: Path, watchdog_ms: int) -> dict[str, float]:
    """The round's figures from the recording's bus timestamps (ms and us as named)."""
    proto = load_protocol(DEVICE)
    commands, sensors, emcy = [], [], []
    for m in read_messages(path):
        if m.arbitration_id == proto.command.frame_id:
            commands.append(m.timestamp)
        elif m.arbitration_id == proto.sensors.frame_id:
            sensors.append(m.timestamp)
        elif (m.arbitration_id == proto.emcy.frame_id
              and int(proto.emcy.decode(bytes(m.data))["FaultCode"]) == FaultCode.WATCHDOG):
            emcy.append(m.timestamp)
    gaps = [(b - a, i) for i, (a, b) in enumerate(zip(commands, commands[1:]))]
    nan = float("nan")
    if not gaps:
        return {"stall_ms": nan, "trip_ms": nan, "over_ticks": nan, "trip_ticks": nan, "after_us": nan,
                "emcy_ms": []}
    gap, i = max(gaps)
    last, resumed = commands[i], commands[i + 1]
    trip = next((t for t in emcy if t > last), None)
    trip_ms = (trip - last) * 1e3 if trip is not None else nan
    # the device's own count: its ticks from the last command to the EMCY's (which sends the
    # EMCY after that tick's sensor frame)
    ticks = sum(1 for s in sensors if last < s < trip) if trip is not None else nan
    after = []
    for t in (t for t in commands[i + 1:] if t <= resumed + AFTER_S):
        newest = max((s for s in sensors if s < t), default=None)
        if newest is not None:
            after.append((t - newest) * 1e6)
    return {"stall_ms": gap * 1e3, "trip_ms": trip_ms, "over_ticks": (trip_ms - watchdog_ms) / TICK_MS,
            "trip_ticks": float(ticks), "emcy_ms": [(t - last) * 1e3 for t in emcy],
            "after_us": max(after) if after else nan}


def one_round(k: int, a: argparse.Namespace, tmp: Path) -> dict:
    channel = f"stall{os.getpid()}r{k}"
    path, report = tmp / f"round{k}.mcap", tmp / f"round{k}.json"
    run = subprocess.Popen(rig_argv("run", DEVICE, "--duration", str(a.duration), "--watchdog-ms",
                                    str(a.watchdog_ms), "--out", str(path), "--report", str(report),
                                    "--channel", channel),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_commands(run, channel, a.commands)
        pid = controller_pid(run)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(a.stall_ms / 1e3)  # the fault itself: the controller is stopped this long
        os.kill(pid, signal.SIGCONT)
        out, err = run.communicate(timeout=a.duration + 120)
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()
    ctl = (json.loads(report.read_text())["reports"].get("controller") or {}) if report.exists() else {}
    trip_line = next((line for line in out.splitlines() if TRIP_TEXT in line), "(no line names the trip)")
    row = measure(path, a.watchdog_ms) if path.exists() else {}
    row.update(watchdog_ms=float(a.watchdog_ms), exit=float(run.returncode),
               answered_us=float(ctl.get("answered_age_max_us", float("nan"))),
               skipped=float((ctl.get("counters") or {}).get("sensor_skipped", float("nan"))))
    if run.returncode not in (0, 1):
        print(f"round {k}: rig run exit {run.returncode}\n{err[-1500:]}", file=sys.stderr)
    return {"row": row, "trip_line": trip_line.strip(), "named": TRIP_TEXT in trip_line,
            "emcy_ms": row.pop("emcy_ms", [])}


def goals(row: dict[str, float], named: bool) -> dict[str, bool]:
    """Each goal met or not (a figure missing from the round: not met)."""
    nan = float("nan")
    return {"fail-safe within watchdog + 1 tick": row.get("trip_ms", nan) <= row["watchdog_ms"] + TICK_MS,
            "... in device ticks": row.get("trip_ticks", nan) <= row["watchdog_ms"] / TICK_MS + 1,
            "no answered sample older than 1 ms": row["answered_us"] <= MAX_AGE_US,
            "exit non-zero naming the trip": row["exit"] != 0 and named}


COLUMNS = (("watchdog ms", "watchdog_ms", 0), ("stall ms", "stall_ms", 1), ("trip ms", "trip_ms", 2),
           ("over wd ticks", "over_ticks", 2), ("device ticks", "trip_ticks", 0), ("answered us", "answered_us", 0),
           ("after CONT us", "after_us", 0), ("skipped", "skipped", 0), ("exit", "exit", 0))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--duration", type=float, default=4.0, help="rig run --duration (s)")
    ap.add_argument("--commands", type=int, default=1000, help="commands on the bus before the stop")
    ap.add_argument("--stall-ms", type=float, default=200.0)
    ap.add_argument("--watchdog-ms", type=int, default=20)
    ap.add_argument("--short", action="store_true", help="one round of a 2 s run (CI)")
    ap.add_argument("--check", action="store_true", help="exit 1 when a goal is not met")
    a = ap.parse_args()
    if a.short:
        a.rounds, a.duration, a.commands = 1, 2.0, 300
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))  # `kill PID`: the finally stops rig run
    print(f"stall: SIGSTOP of the {DEVICE} controller for {a.stall_ms:g} ms after {a.commands} commands, "
          f"rig run --duration {a.duration:g} --watchdog-ms {a.watchdog_ms}, {a.rounds} round(s); "
          f"{bc.load_text()}")
    rounds = []
    with tempfile.TemporaryDirectory(prefix="hilrig-stall-") as tmp:
        for k in range(a.rounds):
            rounds.append(one_round(k, a, Path(tmp)))
    rows = [r["row"] for r in rounds]
    med = bc.medians(rows)
    headers = ["round"] + [h for h, _, _ in COLUMNS] + ["goal"]
    lines = [[f"round {k}"] + [bc.fmt(r.get(key, float("nan")), d) for _, key, d in COLUMNS]
             + ["met" if all(goals(r, info["named"]).values()) else "NOT met"]
             for k, (r, info) in enumerate(zip(rows, rounds))]
    lines.append(["median"] + [bc.fmt(med.get(key, float("nan")), d) for _, key, d in COLUMNS] + [""])
    print(bc.table(headers, lines, first_width=10))
    met_all = True
    for k, (r, info) in enumerate(zip(rows, rounds)):
        g = goals(r, info["named"])
        met_all &= all(g.values())
        print(f"round {k}: " + ", ".join(f"{name} {'met' if ok else 'NOT met'}" for name, ok in g.items())
              + f"; exit {r['exit']:.0f}: {info['trip_line']}")
        if r.get("trip_ms", float("nan")) != r.get("trip_ms", float("nan")):  # none after the stop
            print(f"  watchdog EMCYs at {', '.join(f'{t:+.1f}' for t in info['emcy_ms']) or 'none'} ms from the "
                  f"stall's last command (negative: a delay of the machine tripped it before the stop, and the "
                  f"fail-safe latched)")
    trips = [r["trip_ms"] for r in rows if r.get("trip_ms", float("nan")) == r.get("trip_ms", float("nan"))]
    print(f"goal fail-safe within watchdog + 1 tick ({a.watchdog_ms + TICK_MS:g} ms): "
          f"{sum(t <= a.watchdog_ms + TICK_MS for t in trips)} of {len(rows)} rounds; trip median "
          f"{bc.fmt(statistics.median(trips) if trips else float('nan'), 2)} ms, max "
          f"{bc.fmt(max(trips) if trips else float('nan'), 2)} ms, device ticks "
          f"{' '.join(bc.fmt(r.get('trip_ticks', float('nan')), 0) for r in rows)}; {bc.load_text()}"
          + ("" if a.check else " (not checked: --check)"))
    return 1 if a.check and not met_all else 0


if __name__ == "__main__":
    sys.exit(main())
