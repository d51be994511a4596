"""Benchmark of campaigns: the electrostatic study on 1 worker, 2 local workers, a 2-worker Dask cluster.

``python bench/bench_campaign.py [--runs N] [--rounds R]`` prints, all from the same run:
- wall time of N runs of examples/campaigns/electrostatic-study.toml (the study's settings,
  N = 400 by default) with --workers 1, --workers 2 and a 2-worker Dask LocalCluster
  (processes, 127.0.0.1, no dashboard; its start-up not timed), in rotated order per round;
- scaling efficiency against 1 worker: T1 / (2 T2) (goal >= 85 % on 2 cores);
- Dask's per-task overhead: the wall time per task of no-op tasks through the same cluster,
  as a share of one run's CPU time (goal < 5 %);
- lockstep speed per device with its paper's law: CPU us per 1 ms tick, x real time (goal >= 50x),
  and per part (plant, law, codec, E2E; the rest is the nodes' and the loop's own code);
- a projection of a 10,000-run campaign on a 64-core cluster from those figures.
The machine is shared: every ratio is of figures measured in the same round.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import common  # noqa: F401  (puts the checkout on sys.path)

from rig import registry  # noqa: E402
from rig.sim.campaigns import runner  # noqa: E402
from rig.sim.campaigns.spec import load_campaign, parse_campaign  # noqa: E402
from rig.sim.lockstep import run_lockstep  # noqa: E402
from rig.protocol.e2e import E2EReceiver  # noqa: E402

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


def parts(device: str, ticks: int) -> dict[str, float]:
    """CPU us per tick of the whole lockstep loop and of its parts, replayed on the run's own frames."""
    law, scenario = registry.resolve(device, None, None)
    run_lockstep(device, ticks=200)  # warm imports and caches
    t0 = time.process_time()
    r = run_lockstep(device, ticks=ticks, keep_frames=True)
    total = (time.process_time() - t0) / ticks * 1e6
    proto = r.firmware.proto
    s_id, c_id = proto.sensors.frame_id, proto.command.frame_id
    sensors = [bytes(m.data) for m in r.frames if m.arbitration_id == s_id]
    commands = [bytes(m.data) for m in r.frames if m.arbitration_id == c_id]
    s_vals = [proto.sensors.decode(d) for d in sensors]
    c_vals = [proto.command.decode(d) for d in commands]
    out = {"total": total}
    # plant: the board's apply + step + sense on the run's commands
    dev = registry.make_device(device, scenario, seed=0)
    t0 = time.process_time()
    for cmd in c_vals[:ticks]:
        dev.apply(cmd)
        dev.step()
        dev.sense()
    out["plant"] = (time.process_time() - t0) / ticks * 1e6
    ctl = registry.make_controller(device, law, scenario)
    t0 = time.process_time()
    for k, s in enumerate(s_vals[:ticks]):
        ctl.step(s, k)
    out["law"] = (time.process_time() - t0) / ticks * 1e6
    t0 = time.process_time()
    for i, (sv, cv) in enumerate(zip(s_vals, c_vals)):
        proto.sensors.encode(sv, counter=i % 15)
        proto.sensors.decode(sensors[i])
        proto.command.encode(cv, counter=i % 15)
        proto.command.decode(commands[i])
    out["codec"] = (time.process_time() - t0) / ticks * 1e6
    rx = E2EReceiver()
    t0 = time.process_time()
    for ds, dc in zip(sensors, commands):
        rx.check(s_id, ds)
        rx.check(c_id, dc)
    out["e2e"] = (time.process_time() - t0) / ticks * 1e6
    out["rest"] = total - out["plant"] - out["law"] - out["codec"] - out["e2e"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=400, help="runs per contestant (default 400)")
    ap.add_argument("--rounds", type=int, default=1, help="rounds, order rotated (default 1)")
    ap.add_argument("--ticks", type=int, default=5000, help="ticks per lockstep speed run")
    args = ap.parse_args()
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
    print(f"{'device':14s} {'law':7s} {'us/tick':>8s} {'x real':>7s} {'plant':>6s} {'law':>6s} "
          f"{'codec':>6s} {'E2E':>6s} {'rest':>6s}")
    for dev in registry.DEVICES:
        law, _ = registry.resolve(dev, None, None)
        p = parts(dev, args.ticks)
        print(f"{dev:14s} {law:7s} {p['total']:8.1f} {1e3 / p['total']:6.1f}x {p['plant']:6.1f} "
              f"{p['law']:6.1f} {p['codec']:6.1f} {p['e2e']:6.1f} {p['rest']:6.1f}"
              f"  (goal >= 50x: {'ok' if 1e3 / p['total'] >= 50 else 'MISS'})")
    # the projection takes CPU per run: on a core of its own a run's wall time is its CPU time
    proj = 10_000 * (per_run + o) / 64
    busy = {h: statistics.median(cpus[h]) / (statistics.median(walls[h]) * (1 if h == "1 worker" else 2))
            for h in how}
    print("CPU share the runs got of their workers' wall time (low: the machine was busy with others): "
          + ", ".join(f"{h} {busy[h]:.0%}" for h in how))
    print(f"projection: 10,000 study runs on a 64-core cluster (one worker per core, each as fast as "
          f"this one's, no other load): 10,000 x ({per_run * 1e3:.0f} ms CPU per run + {o * 1e3:.2f} ms "
          f"Dask overhead) / 64 = {proj:.0f} s ({proj / 60:.1f} min), plus the cluster's start-up")

if __name__ == "__main__":
    main()
