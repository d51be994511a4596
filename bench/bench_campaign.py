"""Benchmark of campaigns: the electrostatic study on 1 worker, 2 local workers, a 2-worker Dask cluster.

``python bench/bench_campaign.py [--runs N] [--rounds R]`` prints, all from the same run:
- wall time of N runs of examples/campaigns/electrostatic-study.toml (the study's settings,
  N = 400 by default) with --workers 1, --workers 2 and a 2-worker Dask LocalCluster
  (processes, 127.0.0.1, no dashboard; its start-up not timed), in rotated order per round;
- scaling efficiency against 1 worker: T1 / (2 T2) (goal >= 85 % on 2 cores);
- Dask's per-task overhead: the wall time per task of no-op tasks through the same cluster,
  as a share of one run's CPU time (goal < 5 %);
- lockstep speed per device with its paper's law: CPU us per 1 ms tick, x real time (goal >= 50x),
  and per part (:data:`PARTS`: plant step, board sensing/apply/limits/truth, firmware node,
  codec+E2E, controller node, law, lockstep's loop), each its share of a run with wrappers on
  the parts' entry points (:class:`common.PartTimer`) times the uninstrumented run's us per tick;
- a projection of a 10,000-run campaign on a 64-core cluster from those figures.
The machine is shared: every ratio is of figures measured in the same round.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import common  # puts the checkout on sys.path; the per-part timer

from rig import registry  # noqa: E402
from rig.sim.campaigns import runner  # noqa: E402
from rig.sim.campaigns.spec import load_campaign, parse_campaign  # noqa: E402
from rig.sim.lockstep import run_lockstep  # noqa: E402

STUDY = Path(__file__).resolve().parents[1] / "examples" / "campaigns" / "electrostatic-study.toml"


def _noop(x: int) -> int:
    return x


def campaign(runs: int):
    c = load_campaign(STUDY)
    text = c.source.replace("runs = 200", f"runs = {runs}")
    return parse_campaign(text, str(STUDY))


def timed_campaign(c, how: str, address: str | None) -> tuple[float, float]:
    """(wall s, summed run CPU s) of the whole campaign, fresh output folder."""
    with tempfile.TemporaryDirectory(prefix="bench-campaign-") as tmp:
        t0 = time.perf_counter()
        res = runner.run(c, Path(tmp), workers=1 if how == "1 worker" else 2,
                         scheduler=address if how == "dask 2" else None, progress=False)
        wall = time.perf_counter() - t0
    assert len(res.rows) == c.total
    return wall, sum(r["cpu_s"] for r in res.rows)


def dask_task_overhead(address: str, n: int) -> float:
    """Seconds of wall time per no-op task per worker, through the cluster's scheduler."""
    from distributed import Client
    with Client(address, set_as_default=False) as client:
        client.gather(client.map(_noop, range(50), pure=False))  # warm
        t0 = time.perf_counter()
        client.gather(client.map(_noop, range(n), pure=False))
        return (time.perf_counter() - t0) * len(client.scheduler_info()["workers"]) / n


PARTS = ("plant", "sensing", "firmware", "codec+E2E", "node", "law", "loop")


def instrumented(device: str, ticks: int) -> dict[str, float]:
    """us per tick per part (:data:`PARTS`) of a lockstep run with the device's paper law.

    The classes' methods are wrapped for the run (the codecs' closures on the cached
    protocol), and put back after it.
    """
    from rig.nodes.controller import ControllerNode
    from rig.nodes.device import DeviceFirmware
    from rig.protocol import E2EReceiver, load_protocol
    law, scenario = registry.resolve(device, None, None)
    pt = common.PartTimer(PARTS)
    pt.calibrate()
    patches = [(registry.device_class(device), "step", "plant")]
    patches += [(registry.device_class(device), n, "sensing")
                for n in ("apply", "sense", "limit_faults", "truth", "fail_safe", "reset")]
    patches += [(type(registry.make_controller(device, law, scenario)), n, "law")
                for n in ("step", "monitor", "reset")]
    patches += [(DeviceFirmware, n, "firmware") for n in ("tick", "on_message", "drain")]
    patches += [(ControllerNode, n, "node") for n in ("on_message", "poll", "sync")]
    patches += [(E2EReceiver, "check", "codec+E2E")]
    patches += [(c, n, "codec+E2E") for c in load_protocol(device).codecs for n in ("encode", "decode")]
    patches = [(obj, name, part) for obj, name, part in patches if name in vars(obj)]  # own methods only
    saved = [(obj, name, vars(obj)[name]) for obj, name, _ in patches]
    try:
        for obj, name, part in patches:
            setattr(obj, name, pt.wrap(part, vars(obj)[name]))
        t0 = time.perf_counter_ns()
        run_lockstep(device, ticks=ticks)
        total = time.perf_counter_ns() - t0
    finally:
        for obj, name, f in saved:
            setattr(obj, name, f)
    out = {p: ns / ticks / 1e3 for p, ns in pt.exclusive().items()}
    out["loop"] = pt.loop_ns(total) / ticks / 1e3
    return out


def lockstep_speed(device: str, ticks: int) -> float:
    """CPU us per 1 ms tick of a lockstep run with the device's paper law, uninstrumented."""
    t0 = time.process_time()
    run_lockstep(device, ticks=ticks)
    return (time.process_time() - t0) / ticks * 1e6


def goal(us_per_tick: float) -> str:
    """The lockstep goal's verdict: 50x real time, i.e. at most 20 us of CPU per 1 ms tick."""
    return "ok" if 1e3 / us_per_tick >= 50 else "MISS"


def python_speeds(ticks: int) -> dict[str, float]:
    """us per tick of each device in a child where no C extension imports (the Python twins
    run, :mod:`lockstep_python_only`): the baseline of the same round."""
    done = subprocess.run([sys.executable, str(Path(__file__).with_name("lockstep_python_only.py")),
                           "--ticks", str(ticks)], capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def lockstep_table(ticks: int, rounds: int) -> None:
    """Per device with its paper's law: x real time (uninstrumented) and us per tick per part,
    beside the same runs with every C extension left out (the Python twins), in each round."""
    devices = tuple(registry.DEVICES)
    for dev in devices:
        run_lockstep(dev, ticks=200)  # imports, compiled protocols, caches
    speed: dict[str, list[float]] = {d: [] for d in devices}
    pure: dict[str, list[float]] = {d: [] for d in devices}
    split: dict[str, list[dict[str, float]]] = {d: [] for d in devices}
    print(f"lockstep, {ticks} ticks per run, {rounds} round(s), device order rotated; CPU us per 1 ms tick")
    for rnd in range(max(3, rounds)):
        py = python_speeds(ticks)
        for dev in common.rotated(devices, rnd):
            speed[dev].append(lockstep_speed(dev, ticks))
            pure[dev].append(py[dev])
            raw = instrumented(dev, ticks)
            # wrappers slow what they wrap: each part's share of the instrumented run, of this time
            split[dev].append({k: v / sum(raw.values()) * speed[dev][-1] for k, v in raw.items()})
            print(f"  round {rnd}: {dev:14s} {speed[dev][-1]:6.1f} us/tick = {1e3 / speed[dev][-1]:5.1f}x; "
                  + " ".join(f"{k} {v:.1f}" for k, v in split[dev][-1].items())
                  + f"; Python only {py[dev]:.1f} us/tick")
    print(f"{'device':14s} {'law':7s} {'us/tick':>8s} {'x real':>7s} "
          + " ".join(f"{p:>9s}" for p in PARTS) + "  (medians; parts: shares of an instrumented run)")
    for dev in devices:
        law, _ = registry.resolve(dev, None, None)
        us = statistics.median(speed[dev])
        med = common.medians(split[dev])
        print(f"{dev:14s} {law:7s} {us:8.1f} {1e3 / us:6.1f}x "
              + " ".join(f"{med[p]:9.1f}" for p in PARTS)
              + f"  (goal >= 50x: {goal(us)})")
    for dev in devices:
        us, py = statistics.median(speed[dev]), statistics.median(pure[dev])
        ratio = statistics.median(p / c for p, c in zip(pure[dev], speed[dev]))
        print(f"{dev:14s} Python only {py:6.1f} us/tick = {1e3 / py:5.1f}x (goal: {goal(py)}); "
              f"with the C extensions x{ratio:.2f} faster (median of the rounds' ratios)")


def load() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg()) + f" on {os.cpu_count()} cores"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=400, help="runs per contestant (default 400)")
    ap.add_argument("--rounds", type=int, default=1, help="rounds, order rotated (default 1)")
    ap.add_argument("--ticks", type=int, default=5000, help="ticks per lockstep speed run")
    ap.add_argument("--lockstep-only", action="store_true", help="only the lockstep speed table")
    ap.add_argument("--no-lockstep", action="store_true",
                    help="without the lockstep speed table (its own run: --lockstep-only)")
    args = ap.parse_args()
    print(load())
    if args.lockstep_only:
        lockstep_table(args.ticks, args.rounds)
        print(load())
        return
    from distributed import LocalCluster
    c = campaign(args.runs)
    print(f"electrostatic study, {args.runs} runs ({c.cases[0].name}, {c.cases[0].scenario}), "
          f"{args.rounds} round(s)")
    t_start = time.perf_counter()
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None)
    print(f"Dask LocalCluster start-up: {time.perf_counter() - t_start:.1f} s (not in the times below)")
    how = ("1 worker", "2 workers", "dask 2")
    walls: dict[str, list[float]] = {h: [] for h in how}
    cpus: dict[str, list[float]] = {h: [] for h in how}
    over: list[float] = []
    try:
        for rnd in range(args.rounds):
            for h in common.rotated(how, rnd):
                w, cpu = timed_campaign(c, h, cluster.scheduler_address)
                walls[h].append(w)
                cpus[h].append(cpu)
                print(f"  round {rnd}: {h:9s} {w:7.1f} s wall, {cpu / args.runs * 1e3:6.0f} ms CPU per run")
            over.append(dask_task_overhead(cluster.scheduler_address, max(200, args.runs)))
    finally:
        cluster.close()
    med = {h: statistics.median(walls[h]) for h in how}
    per_run = statistics.median(cpus["1 worker"]) / args.runs
    print(f"{'contestant':12s} {'wall s':>8s} {'runs/s':>7s} {'efficiency':>10s}")
    for h in how:
        eff = med["1 worker"] / (med[h] * (1 if h == "1 worker" else 2))
        print(f"{h:12s} {med[h]:8.1f} {args.runs / med[h]:7.2f} {eff:10.1%}"
              + ("" if h == "1 worker" else f"  (goal >= 85 %: {'ok' if eff >= 0.85 else 'MISS'})"))
    o = statistics.median(over)
    print(f"Dask per-task overhead: {o * 1e3:.2f} ms per task per worker = {o / per_run:.2%} of a run's "
          f"{per_run * 1e3:.0f} ms CPU (goal < 5 %: {'ok' if o / per_run < 0.05 else 'MISS'})")
    if not args.no_lockstep:
        lockstep_table(args.ticks, args.rounds)
    # the projection takes CPU per run: on a core of its own a run's wall time is its CPU time
    proj = 10_000 * (per_run + o) / 64
    busy = {h: statistics.median(cpus[h]) / (statistics.median(walls[h]) * (1 if h == "1 worker" else 2))
            for h in how}
    print("CPU share the runs got of their workers' wall time (low: the machine was busy with others): "
          + ", ".join(f"{h} {busy[h]:.0%}" for h in how))
    print(f"projection: 10,000 study runs on a 64-core cluster (one worker per core, each as fast as "
          f"this one's, no other load): 10,000 x ({per_run * 1e3:.0f} ms CPU per run + {o * 1e3:.2f} ms "
          f"Dask overhead) / 64 = {proj:.0f} s ({proj / 60:.1f} min), plus the cluster's start-up")
    print(load())

if __name__ == "__main__":
    main()
