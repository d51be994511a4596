"""Benchmark of the 1 kHz tick clock beside a naive sleep loop and cyclictest, interleaved.

    python bench/bench_clock.py [--seconds 20] [--rounds 5] [--short]

Each contestant runs ``--seconds`` in total, split into ``--rounds`` short
rounds; every round runs all of them one after the other (order rotated per
round), each in a fresh process, so drifting noise hits all alike. Figures are
medians over rounds; the ratio is the median of the per-round ratios.

- ``clock``: :class:`rig.realtime.clock.TickClock` (absolute deadlines, sleep to each,
  the wake-up advanced by the least wake-up latency it measured; its
  ``|wake-ups|`` view counts early starts as much as late ones);
- ``clock-plain``: the same clock with ``wake_advance=False``;
- ``naive``: ``time.sleep(0.001)`` in a loop; its lateness is each interval's
  excess over 1 ms (it has no deadlines: it drifts, so its rate is shown);
- ``cyclictest -m -p 90 -i 1000`` (rt-tests), the C floor of a sleeping thread.
  It also holds a PM QoS CPU latency target of 0 us while it runs
  (``/dev/cpu_dma_latency``): idle CPUs poll rather than halt, so its timer
  wakes it at once.  ``cyclictest --laptop`` runs it without that request.

The Python loops run with :func:`rig.realtime.sched.apply_realtime` at SCHED_FIFO
priority 90 (cyclictest's) and again without SCHED_FIFO (timer slack, locked
memory and frozen GC kept); ``+QoS`` rows also hold cyclictest's 0 us latency
target, so they stand on its footing and are compared with it, the others
with ``cyclictest --laptop``.  A miss is a tick a whole period or more late.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common as bc  # noqa: E402
from rig.realtime.clock import TickClock  # noqa: E402
from rig.realtime.sched import apply_realtime  # noqa: E402

PERIOD_NS = 1_000_000
FIFO_PRIORITY = 90  # cyclictest's -p 90: the same footing
HIST_US = 20_000  # cyclictest histogram range; beyond it counts as overflow at its max


def _realtime(fifo: bool, qos: bool):
    """cyclictest's priority if ``fifo``; its 0 us CPU latency target if ``qos``."""
    return apply_realtime(priority=FIFO_PRIORITY if fifo else None,
                          cpu_latency_us=0 if qos else None)


def _clock_worker(n: int, fifo: bool, qos: bool, out, advance: bool = True) -> None:
    rt = _realtime(fifo, qos)
    clock = TickClock(PERIOD_NS, wake_advance=advance)
    slept = np.zeros(n, dtype=bool)  # ticks reached by a sleep, not by catching up after a stall
    clock.start()
    t0 = time.perf_counter()
    while clock.k < n:
        slept[clock.k] = clock.remaining_s() > 0
        clock.sleep()
        clock.begin_tick()
        clock.end_tick()
    late = clock.lateness.values_us()
    views = {"every tick": late, "wake-ups": late[slept]}
    if advance:
        views["|wake-ups|"] = np.abs(late[slept])
    summary = rt.summary() + (f"; wake-up advance {clock.advance_ns / 1000:.1f} us at the end, "
                              f"{clock.early} of {n} ticks begun early" if advance else "")
    out.put((views, n / (time.perf_counter() - t0), summary))


def _naive_worker(n: int, fifo: bool, qos: bool, out) -> None:
    rt = _realtime(fifo, qos)
    late = np.zeros(n, dtype=np.int64)
    t0 = prev = time.perf_counter_ns()
    for i in range(n):
        time.sleep(0.001)
        now = time.perf_counter_ns()
        late[i] = now - prev - PERIOD_NS
        prev = now
    out.put(({"": late / 1000.0}, n / ((prev - t0) / 1e9), rt.summary()))


def run_python(ctx, kind: str, n: int, fifo: bool,
               qos: bool) -> tuple[dict[str, dict[str, float]], str]:
    """One run in a fresh process: a row of figures per way of counting, and what it was granted."""
    out = ctx.Queue()
    if kind == "naive":
        proc = ctx.Process(target=_naive_worker, args=(n, fifo, qos, out))
    else:
        proc = ctx.Process(target=_clock_worker, args=(n, fifo, qos, out, kind == "clock"))
    proc.start()
    lates, rate, rt = out.get(timeout=n / 1000 * 3 + 30)
    proc.join(10)
    rows = {}
    for view, late_us in lates.items():
        rows[view] = bc.late_row(late_us)
        rows[view]["rate"] = rate
    return rows, rt


def _policy(fifo: bool) -> str:
    return "SCHED_FIFO" if fifo else "SCHED_OTHER"


def parse_histogram(text: str) -> np.ndarray:
    """Latency samples (us) from ``cyclictest -h`` output; overflows placed at the max."""
    counts: list[tuple[int, int]] = []
    overflows = max_us = 0
    for line in text.splitlines():
        if line.startswith("# Histogram Overflows:"):
            overflows = int(line.split(":")[1].split()[0])
        elif line.startswith("# Max Latencies:"):
            max_us = int(line.split(":")[1].split()[0])
        elif line[:1].isdigit():
            bucket, count = line.split()[:2]
            if int(count):
                counts.append((int(bucket), int(count)))
    samples = [np.full(c, b, dtype=float) for b, c in counts]
    samples.append(np.full(overflows, float(max(max_us, HIST_US)), dtype=float))
    return np.concatenate(samples)


def run_cyclictest(exe: str, n: int, laptop: bool = False) -> dict[str, float]:
    argv = [exe, "-m", "-p", str(FIFO_PRIORITY), "-i", "1000", "-l", str(n), "-q", "-h", str(HIST_US)]
    if laptop:
        argv.append("--laptop")  # no PM QoS latency target
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=n / 1000 * 3 + 30)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed ({proc.returncode}): {proc.stderr.strip()}")
    row = bc.late_row(parse_histogram(proc.stdout))
    row["rate"] = 1000.0  # absolute deadlines: no drift
    return row


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds per contestant in all (default 20)")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds (default 5)")
    ap.add_argument("--short", action="store_true", help="2 s per contestant in 2 rounds (CI)")
    ap.add_argument("--no-fifo", action="store_true", help="skip the SCHED_FIFO runs")
    args = ap.parse_args(argv)
    seconds, rounds = (2.0, 2) if args.short else (args.seconds, args.rounds)
    if seconds <= 0 or rounds < 1:
        ap.error("--seconds must be positive and --rounds at least 1")
    n = max(100, int(seconds * 1000 / rounds))
    exe = shutil.which("cyclictest")
    runs: dict[str, tuple[str, bool, bool]] = {}  # name -> (loop, SCHED_FIFO, PM QoS 0 us)
    if not args.no_fifo:
        runs.update({"clock SCHED_FIFO +QoS": ("clock", True, True),
                     "clock SCHED_FIFO": ("clock", True, False),
                     "clock-plain SCHED_FIFO": ("clock-plain", True, False),
                     "naive SCHED_FIFO +QoS": ("naive", True, True),
                     "naive SCHED_FIFO": ("naive", True, False)})
    runs.update({"clock SCHED_OTHER": ("clock", False, False),
                 "naive SCHED_OTHER": ("naive", False, False)})
    c_runs = {"cyclictest": False, "cyclictest --laptop": True} if exe else {}
    order = list(c_runs) + list(runs)
    ctx = mp.get_context("spawn")
    results: dict[str, list[dict[str, float]]] = {}
    granted: dict[str, str] = {}
    print(f"clock benchmark: 1 kHz, {rounds} interleaved rounds of {n} ticks per contestant; "
          f"start: {bc.load_text()}")
    if not exe:
        print("cyclictest not found (apt-get install rt-tests): its column is skipped")
    for r in range(rounds):
        for name in bc.rotated(order, r):
            steal0 = bc.steal_seconds()
            if name in c_runs:
                rows = {"": run_cyclictest(exe, n, laptop=c_runs[name])}
            else:
                kind, fifo, qos = runs[name]
                rows, granted[name] = run_python(ctx, kind, n, fifo, qos)
            steal_ms = (bc.steal_seconds() - steal0) * 1e3
            for view, row in rows.items():
                row["steal_ms"] = steal_ms
                results.setdefault(f"{name} ({view})" if view else name, []).append(row)
    print(f"end: {bc.load_text()}")
    print("tick lateness, us: median over rounds of each round's figure; steal = CPU time the "
          "hypervisor took from this VM during the run")
    table = []
    for name, rounds_ in results.items():
        m = bc.medians(rounds_)
        table.append([name, *(bc.fmt(m[k]) for k in bc.LATE_KEYS), bc.fmt(m["misses"], 0),
                      bc.fmt(m["rate"], 0), bc.fmt(m["steal_ms"], 0)])
    print(bc.table(["loop", "p50", "p99", "p99.9", "max", "misses/round", "ticks/s", "steal ms"],
                   table, first_width=40))
    print("(wake-ups: one sample per sleep, as cyclictest counts; every tick: the catch-up ticks after "
          "a stall too, as the rig sees them)")
    for name, text in granted.items():
        print(f"  {name}: {text}")
    if exe:
        for name in results:
            if name in c_runs:
                continue
            base = "cyclictest" if "+QoS" in name else "cyclictest --laptop"
            print(f"{name}: p99 = {bc.median_ratio(results[name], results[base], 'p99'):.2f}x "
                  f"{base}'s (median of per-round ratios)")
        if not args.no_fifo:
            for clock, base, footing in (
                    ("clock SCHED_FIFO +QoS", "cyclictest", "on cyclictest's footing (SCHED_FIFO "
                     "90, memory locked, PM QoS 0 us: what `cyclictest -m -p 90 -i 1000` holds)"),
                    ("clock SCHED_FIFO", "cyclictest --laptop", "both without PM QoS")):
                ratio = bc.median_ratio(results[f"{clock} (wake-ups)"], results[base], "p99")
                print(f"goal: clock p99 (wake-ups) within 2x of {base}'s, {footing}: "
                      f"{'met' if ratio <= 2.0 else 'NOT met'} ({ratio:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
