"""Who held the CPU while a real-time loop waited: wake-up latency per SCHED_FIFO task, from the
kernel's scheduler trace.

``sudo python bench/trace_wakeups.py -- rig run hydraulic --duration 30`` records the
``sched_wakeup`` and ``sched_switch`` events (tracefs, mounted if it is not) while the command
runs, then prints, for every SCHED_FIFO task that woke often, its wake-up to running latency
(p50, p99, p99.9, max) and, for each wait over ``--over`` us, the task that ran on that CPU
until the woken one got it: a kernel thread there is a wait no priority shortens (it held the
CPU in a section that cannot be preempted).  ``--trace FILE`` reads a saved trace instead.

Root only (tracefs); it changes the tracing state while it runs and turns it off after.
"""

from __future__ import annotations

import argparse
import collections
import re
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

TRACEFS = Path("/sys/kernel/tracing")
EVENTS = ("sched:sched_wakeup", "sched:sched_switch")
# "  python3-7775  [001] d..2. 46701.355245: sched_switch: prev_comm=..."
LINE = re.compile(r"^\s*.+?-(\d+)\s+\[(\d+)\]\s+\S+\s+([\d.]+): (sched_wakeup|sched_switch): (.*)$")
WAKEUP = re.compile(r"comm=(.*) pid=(\d+) prio=(\d+) target_cpu=(\d+)")
SWITCH = re.compile(r"prev_comm=(.*) prev_pid=(\d+) prev_prio=(\d+) prev_state=(\S+) ==> "
                    r"next_comm=(.*) next_pid=(\d+) next_prio=(\d+)")
FIFO_PRIO = 100  # the trace's prio: 0..99 real-time (99 - the SCHED_FIFO priority), 100.. fair


@dataclass
class Task:
    comm: str
    prio: int
    waits_us: list[float] = field(default_factory=list)
    blamed: collections.Counter = field(default_factory=collections.Counter)  # (holder) -> waits over the bound
    blamed_us: collections.Counter = field(default_factory=collections.Counter)


def analyse(lines, over_us: float) -> dict[int, Task]:
    """Per real-time task: every wake-up's latency, and who ran before it on the waits over
    ``over_us``.  Lines that are not scheduler events are skipped."""
    tasks: dict[int, Task] = {}
    woken: dict[int, float] = {}
    for line in lines:
        m = LINE.match(line)
        if m is None:
            continue
        t, what, rest = float(m.group(3)), m.group(4), m.group(5)
        if what == "sched_wakeup":
            w = WAKEUP.search(rest)
            if w is not None and int(w.group(3)) < FIFO_PRIO:
                pid = int(w.group(2))
                tasks.setdefault(pid, Task(w.group(1), int(w.group(3))))
                woken.setdefault(pid, t)  # the first wake-up counts until it runs
            continue
        s = SWITCH.search(rest)
        if s is None:
            continue
        pid = int(s.group(6))
        if pid in woken:
            wait = (t - woken.pop(pid)) * 1e6
            task = tasks[pid]
            task.waits_us.append(wait)
            if wait > over_us:
                holder = "idle" if int(s.group(2)) == 0 else s.group(1)
                task.blamed[holder] += 1
                task.blamed_us[holder] += wait
    return tasks


def report(tasks: dict[int, Task], over_us: float, min_wakeups: int) -> str:
    out = []
    for pid, task in sorted(tasks.items(), key=lambda kv: kv[1].prio):
        if len(task.waits_us) < min_wakeups:
            continue
        a = np.asarray(task.waits_us)
        p50, p99, p999 = np.percentile(a, (50, 99, 99.9))
        out.append(f"{task.comm}-{pid} (SCHED_FIFO {99 - task.prio}): {a.size} wake-ups, latency p50 "
                   f"{p50:.0f} us, p99 {p99:.0f}, p99.9 {p999:.0f}, max {a.max():.0f}; "
                   f"{int((a > over_us).sum())} over {over_us:g} us")
        for holder, n in task.blamed.most_common():
            out.append(f"    {n:4d} behind {holder} (mean {task.blamed_us[holder] / n:.0f} us)")
    return "\n".join(out)


def _write(name: str, text: str) -> None:
    (TRACEFS / name).write_text(text)


def record(argv: list[str], buffer_kb: int) -> tuple[int, str]:
    """Run ``argv`` with the scheduler events traced; its exit code and the trace."""
    mounted = not (TRACEFS / "trace").exists()
    if mounted:
        subprocess.run(["mount", "-t", "tracefs", "nodev", str(TRACEFS)], check=True)
    try:
        return _record(argv, buffer_kb)
    finally:
        if mounted:
            subprocess.run(["umount", str(TRACEFS)], check=False)


def _record(argv: list[str], buffer_kb: int) -> tuple[int, str]:
    size = (TRACEFS / "buffer_size_kb").read_text()  # "1408", or "7 (expanded: 1408)" before first use
    before_kb = (re.search(r"expanded: (\d+)", size) or re.match(r"\s*(\d+)", size)).group(1)
    _write("tracing_on", "0")
    _write("trace", "")
    _write("buffer_size_kb", str(buffer_kb))
    _write("set_event", "\n".join(EVENTS) + "\n")
    _write("tracing_on", "1")
    try:
        code = subprocess.call(argv)
    finally:
        _write("tracing_on", "0")
    text = (TRACEFS / "trace").read_text()
    _write("set_event", "")
    _write("trace", "")
    _write("buffer_size_kb", before_kb)
    return code, text


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--over", type=float, default=300.0, help="name who held the CPU for waits over this, us")
    p.add_argument("--min-wakeups", type=int, default=1000, help="report tasks woken at least this often")
    p.add_argument("--buffer-kb", type=int, default=60000, help="trace buffer per CPU")
    p.add_argument("--trace", type=Path, help="analyse a saved trace instead of running a command")
    p.add_argument("--save", type=Path, help="keep the recorded trace in this file")
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- the command to trace")
    args = p.parse_args(argv)
    code = 0
    if args.trace is not None:
        text = args.trace.read_text()
    else:
        command = args.command[1:] if args.command[:1] == ["--"] else args.command
        if not command:
            p.error("give a command after --, or --trace FILE")
        code, text = record(command, args.buffer_kb)
        if args.save is not None:
            args.save.write_text(text)
    print(report(analyse(text.splitlines(), args.over), args.over, args.min_wakeups))
    return code


if __name__ == "__main__":
    sys.exit(main())
