"""Memory of a running ``rig run``: every process's RSS sampled every 10 s while it runs.

``python bench/bench_memory.py --duration 600`` starts ``rig run hydraulic --duration D``,
samples the RSS of ``rig run`` and each of its children (bus server, recorder, device,
controller) every ``--every`` seconds with psutil, and prints per process: start RSS
(first sample), end RSS (last sample while it ran), the slope of a least-squares line
through the samples (kB/s; goal < 10 kB/s) and, as the baseline, the RSS of a bare
``python -c "import can, numpy"``.  The real-time processes lock their memory
(mlockall), so their RSS is everything they mapped.  Exit 1 when a slope misses the goal.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parents[1]
GOAL_KB_S = 10.0
WARMUP_S = 15.0  # of each process's life: imports, locking, rings filling; not in the slope
ROLE_OF = {"serve": "bus", "record": "recorder", "device": "device", "control": "controller",
           "run": "rig run"}


def bare_rss_mb() -> float:
    """RSS of a bare interpreter that imported python-can and numpy."""
    proc = subprocess.Popen([sys.executable, "-c", "import can, numpy, sys; print(1, flush=True); "
                             "sys.stdin.read()"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    proc.stdout.readline()  # imported
    rss = psutil.Process(proc.pid).memory_info().rss / 1e6
    proc.stdin.close()
    proc.wait(10)
    return rss


def role(p: psutil.Process) -> str:
    try:
        argv = p.cmdline()
    except psutil.Error:
        return "?"
    words = argv[3:5] if len(argv) > 4 and argv[1:3] == ["-m", "rig.cli.main"] else argv[1:3]
    for w in words:
        if w in ROLE_OF:
            return ROLE_OF[w]
    return " ".join(argv[1:4])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=600.0, help="seconds of rig run (default 600)")
    ap.add_argument("--every", type=float, default=10.0, help="seconds between samples (default 10)")
    args = ap.parse_args(argv)
    baseline = bare_rss_mb()
    out = Path(tempfile.mkdtemp(prefix="bench-memory-"))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    run = subprocess.Popen([sys.executable, "-m", "rig.cli.main", "run", "hydraulic", "--duration",
                            f"{args.duration:g}", "--out", str(out)], env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    parent = psutil.Process(run.pid)
    samples: dict[tuple[int, str], list[tuple[float, float]]] = {}
    t0 = time.monotonic()
    while run.poll() is None:
        try:
            procs = [parent, *parent.children(recursive=True)]
        except psutil.NoSuchProcess:
            break
        now = time.monotonic() - t0
        for p in procs:
            try:
                age = time.time() - p.create_time()
                samples.setdefault((p.pid, role(p)), []).append((now, age, p.memory_info().rss / 1e6))
            except psutil.Error:
                pass
        try:
            run.wait(args.every)  # sleeps until the next sample, or the end of the run
        except subprocess.TimeoutExpired:
            pass
    summary = run.communicate()[0]
    print(f"rig run hydraulic --duration {args.duration:g}: exit {run.returncode}, "
          f"RSS sampled every {args.every:g} s")
    print(f"baseline: python -c 'import can, numpy'  {baseline:7.1f} MB")
    print(f"start: the first sample at least {WARMUP_S:g} s into the process's life; slope: "
          f"least squares over those samples")
    print(f"{'process':<12}{'pid':>8}{'samples':>9}{'start MB':>10}{'end MB':>9}{'slope kB/s':>12}  goal")
    ok = True
    for (pid, name), rows in sorted(samples.items(), key=lambda kv: kv[0][1]):
        steady = [r for r in rows if r[1] >= WARMUP_S]
        t = np.array([r[0] for r in steady])
        mb = np.array([r[2] for r in steady])
        if len(steady) < 2:
            print(f"{name:<12}{pid:>8}{len(steady):>9}  (too short-lived to measure)")
            continue
        slope = float(np.polyfit(t, mb, 1)[0]) * 1e3
        good = not slope > GOAL_KB_S
        ok &= good
        print(f"{name:<12}{pid:>8}{len(steady):>9}{mb[0]:>10.1f}{mb[-1]:>9.1f}{slope:>12.2f}  "
              f"{'ok' if good else 'MISSED'}")
    if run.returncode:
        print(summary)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
