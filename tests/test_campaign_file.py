"""Campaign files: the same table in-process, on a local pool, on Dask; resume; criteria."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from rig.sim.faultcampaign import electrostatic_study
from rig.sim.campaigns import runner
from rig.sim.campaigns.execute import run_one
from rig.sim.campaigns.spec import load_campaign, parse_campaign, wilson
from rig.cli.main import main
from rig.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
# 40 short runs: 2 cases x 20 seeds, drawn parameters, frame loss, delays (1.2 s of board time each)
CAMPAIGN = """
[campaign]
name = "small"
runs = 20
seed = 7
duration = 12.0

[defaults]
device = "electrostatic"
controller = "blf-of"
scenario = "sp0.6"
parameters = {k = {dist = "normal", std = 0.1}, m = {dist = "uniform", low = -0.2, high = 0.2}}
faults = [{kind = "drop", rate = 0.02, frames = ["sensors", "command"], start = 0.1, end = 1.1}]
detect = ["ctl.sensor_lost", "fw.e2e_lost"]

[[case]]
name = "loss"

[[case]]
name = "loss+delay"
controller = "blf-fs"
faults = [{kind = "drop", rate = 0.02, frames = ["sensors", "command"], start = 0.1, end = 1.1},
          {kind = "delay", rate = 0.02, delay = 0.0015, frames = ["sensors"], start = 0.1, end = 1.1}]
detect = ["ctl.sensor_lost", "fw.e2e_lost", "ctl.sensor_stale"]

[[criterion]]
metric = "margin"
min = 0.0

[[criterion]]
metric = "fail_safe"
equals = false
"""


def _file(tmp_path: Path, text: str = CAMPAIGN, name: str = "c.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _table(out: Path):
    """The results without the CPU-time column (the only one that is not a function of the seed)."""
    return pq.read_table(out / "results.parquet").drop(["cpu_s"])


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> tuple[Path, Path]:
    """The campaign run in this process (--workers 1): the table every other way must give."""
    tmp = tmp_path_factory.mktemp("campaign")
    path = _file(tmp)
    out = tmp / "w1"
    assert main(["campaign", "run", str(path), "--workers", "1", "--out", str(out), "--no-plots"]) == 0
    return path, out


@pytest.fixture(scope="module")
def few(tmp_path_factory) -> tuple[Path, Path]:
    """The same campaign with 4 seeds a case (8 runs), in this process: what the pool and the
    Dask clusters must give (they spend their time on starting, not on the runs)."""
    tmp = tmp_path_factory.mktemp("few")
    path = _file(tmp, CAMPAIGN.replace("runs = 20", "runs = 4"))
    out = tmp / "w1"
    assert main(["campaign", "run", str(path), "--workers", "1", "--out", str(out), "--no-plots"]) == 0
    assert _table(out).num_rows == 8
    return path, out


@pytest.mark.slow  # the forty-run reference campaign: ~5 s of CPU
def test_forty_runs_one_row_each_with_inputs_and_outputs(reference):
    t = _table(reference[1])
    assert t.num_rows == 40 and t.column("run").to_pylist() == list(range(40))
    assert t.column("seed").to_pylist() == [7 + i for i in range(20)] * 2
    assert {"param_k", "param_m", "margin", "IAPE", "faults_injected", "passed"} <= set(t.column_names)
    k = t.column("param_k").to_pylist()
    assert len(set(k)) == 40 and all(0.5 < x < 1.5 for x in k)
    assert all(t.column("passed").to_pylist())
    inj, det = t.column("faults_injected").to_pylist(), t.column("faults_detected").to_pylist()
    assert all(i > 0 for i in inj) and inj[:20] == det[:20]  # every lost frame found by the E2E counters
    # a delayed frame counts twice: the gap it leaves, then its late counter
    assert all(d >= i for i, d in zip(inj[20:], det[20:]))


@pytest.mark.slow
def test_two_local_workers_give_the_same_table(few, tmp_path):
    path, out1 = few
    out = tmp_path / "w2"
    assert main(["campaign", "run", str(path), "--workers", "2", "--out", str(out), "--no-plots"]) == 0
    assert _table(out).equals(_table(out1))


@pytest.mark.slow
def test_dask_local_cluster_gives_the_same_table(few, tmp_path):
    from distributed import LocalCluster
    path, out1 = few
    out = tmp_path / "dask"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        assert main(["campaign", "run", str(path), "--scheduler", cluster.scheduler_address,
                     "--out", str(out), "--no-plots"]) == 0
    assert _table(out).equals(_table(out1))


def _wait(predicate, what: str, deadline_s: float, procs=()) -> None:
    """Poll for a file or a state (a line, a file) until the deadline; fail naming it."""
    end = time.monotonic() + deadline_s
    while not predicate():
        for p in procs:
            assert p.poll() is None, f"{p.args[:3]} exited {p.returncode} while waiting for {what}"
        assert time.monotonic() < end, f"no {what} within {deadline_s} s"
        time.sleep(0.05)


@pytest.mark.slow
def test_dask_scheduler_and_workers_as_processes(few, tmp_path):
    from distributed import Client
    path, out1 = few
    sched_file = tmp_path / "scheduler.json"
    procs = []
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    try:
        procs.append(subprocess.Popen(["dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
                                       "--scheduler-file", str(sched_file), "--no-dashboard"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))
        # startup imports on a loaded 2-core machine take seconds; 120 s is far beyond that
        _wait(lambda: sched_file.exists() and sched_file.stat().st_size > 0, "scheduler file", 120, procs)
        for _ in range(2):
            procs.append(subprocess.Popen(["dask", "worker", "--scheduler-file", str(sched_file),
                                           "--host", "127.0.0.1", "--nthreads", "1", "--no-dashboard"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        with Client(address, timeout="60s") as client:
            client.wait_for_workers(2, timeout=120)
        out = tmp_path / "cluster"
        assert main(["campaign", "run", str(path), "--scheduler", address, "--out", str(out),
                     "--no-plots"]) == 0
        assert _table(out).equals(_table(out1))
    finally:
        for p in reversed(procs):  # ours, by PID
            if p.poll() is None:
                p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.mark.slow
def test_resume_after_kill_9_gives_the_same_table(reference, tmp_path):
    path, out1 = reference
    out = tmp_path / "killed"
    journal = out / runner.JOURNAL
    cmd = [sys.executable, "-m", "rig.cli.main", "campaign", "run", str(path), "--workers", "1",
           "--out", str(out), "--no-plots"]
    def lines() -> int:
        return journal.read_bytes().count(b"\n") if journal.exists() else 0

    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait(lambda: lines() >= 12, "12 journal lines", 120, [proc])
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    done = lines()
    assert 12 <= done < 40, f"the campaign was to be killed in the middle, it had {done} runs"
    assert main(["campaign", "run", str(path), "--workers", "1", "--out", str(out), "--no-plots"]) == 0
    assert _table(out).equals(_table(out1))
    assert lines() == 40  # the runs done before the kill were not run again


@pytest.mark.slow  # the forty-run reference campaign: ~5 s of CPU
def test_resume_drops_a_line_cut_short(reference, tmp_path):
    path, out1 = reference
    out = tmp_path / "cut"
    out.mkdir()
    src = (out1 / runner.JOURNAL).read_bytes().splitlines(keepends=True)
    (out / runner.META).write_bytes((out1 / runner.META).read_bytes())
    (out / runner.JOURNAL).write_bytes(b"".join(src[:38]) + src[38][:20])  # killed mid-write
    res = runner.run(load_campaign(path), out, workers=1, progress=False)
    assert res.ran == 2
    assert [r["run"] for r in res.rows] == list(range(40))


@pytest.mark.slow  # the forty-run reference campaign: ~5 s of CPU
def test_another_campaign_in_the_same_out_is_refused(reference, tmp_path):
    other = _file(tmp_path, CAMPAIGN.replace("seed = 7", "seed = 8"))
    with pytest.raises(ConfigError, match="another campaign"):
        runner.run(load_campaign(other), reference[1], workers=1, progress=False)


def test_criteria_fail_on_a_crafted_case(tmp_path, capsys):
    # an error bound no law meets, and a controller that stops at once: both must fail
    text = CAMPAIGN.replace("runs = 20", "runs = 2") + """
[[case]]
name = "impossible bound"
criteria = [{metric = "IAPE", max = 1e-9}]
"""
    path = _file(tmp_path, text)
    out = tmp_path / "fail"
    assert main(["campaign", "run", str(path), "--workers", "1", "--out", str(out)]) == 1
    t = pq.read_table(out / "results.parquet").to_pylist()
    bad = [r for r in t if not r["passed"]]
    assert [r["case"] for r in bad] == ["impossible bound"] * 2
    assert all(r["failed"] == "IAPE <= 1e-09" for r in bad)
    assert all((out / r["recording"]).stat().st_size > 1000 for r in bad)  # failing runs keep MCAP
    assert all(r["recording"] is None for r in t if r["passed"])
    text = capsys.readouterr().out
    assert "passed 4 / 6" in text and "FAILED IAPE <= 1e-09" in text
    assert f"--only {bad[0]['run']}" in text and "rig run electrostatic --controller blf-of --scenario sp0.6" in text
    assert "--view" in text and "--fault drop:ids=" in text
    assert {p.name for p in (out / "plots").iterdir()} == {"histograms.png", "parameters.png"}


def test_run_is_a_function_of_its_spec():
    c = parse_campaign(CAMPAIGN)
    a, b = run_one(c.run_spec(3))["row"], run_one(c.run_spec(3))["row"]
    a.pop("cpu_s"), b.pop("cpu_s")
    assert a == b and a["seed"] == 10


def test_electrostatic_study_file_is_the_study(tmp_path):
    """examples/campaigns/electrostatic-study.toml and rig.sim.faultcampaign.electrostatic_study agree."""
    text = (ROOT / "examples/campaigns/electrostatic-study.toml").read_text()
    text = text.replace("runs = 200", "runs = 3").replace("seed = 0", "seed = 0\nduration = 20.0")
    c = parse_campaign(text)
    rows = [run_one(c.run_spec(i))["row"] for i in range(3)]
    s = electrostatic_study(3, duration=20.0)
    assert s.contacts == sum(r["contact"] for r in rows) == 0
    assert s.min_margin == min(r["margin"] for r in rows)
    assert s.frames_lost == sum(r["frames_affected"] for r in rows)
    assert s.frames_sent == sum(r["frames_sent"] for r in rows)


def test_fault_campaign_file_detects_every_fault(tmp_path):
    path = ROOT / "examples/campaigns/faults-hydraulic.toml"
    out = tmp_path / "faults"
    assert main(["campaign", "run", str(path), "--workers", "1", "--out", str(out), "--no-plots"]) == 0
    t = {r["case"]: r for r in pq.read_table(out / "results.parquet").to_pylist()}
    assert t["drop 1 %"]["faults_detected"] == t["drop 1 %"]["faults_injected"] > 5
    assert 19 <= t["controller killed"]["latency_ms_max"] <= 22
    assert t["sensor bias"]["faults_detected"] == 0


@pytest.mark.parametrize("text, needle", [
    ("[campaign]\nruns = 0\n[defaults]\ndevice = 'gyro'\n", "runs"),
    ("[defaults]\ndevice = 'toaster'\n", "device 'toaster'"),
    ("[defaults]\ndevice = 'gyro'\nparameters = {nope = {std = 0.1, dist = 'normal'}}\n", "no parameter 'nope'"),
    ("[defaults]\ndevice = 'gyro'\nparameters = {wx2 = {dist = 'cauchy'}}\n", "dist 'cauchy'"),
    ("[defaults]\ndevice = 'gyro'\nfaults = [{kind = 'explode'}]\n", "unknown fault kind"),
    ("[defaults]\ndevice = 'gyro'\n[[criterion]]\nmetric = 'IAPE'\nmin = 1\nmax = 2\n", "exactly one"),
    ("[defaults]\ndevice = 'gyro'\nbogus = 1\n", "unknown key"),
    ("[defaults]\ndevice = 'gyro'\nspread = {preset = 'fabrication', fraction = 0.1}\n"
     "parameters = {wx2 = {low = -0.1, high = 0.1}}\n", "either a spread preset"),
])
def test_bad_campaign_files_name_the_problem(text, needle):
    with pytest.raises(ConfigError, match=needle):
        parse_campaign(text)


def test_wilson_interval():
    lo, hi = wilson(40, 40)
    assert hi == 1.0 and 0.91 < lo < 0.92  # 40 / 40: the rule of three's neighbour
    lo, hi = wilson(20, 40)
    assert lo < 0.5 < hi and abs((0.5 - lo) - (hi - 0.5)) < 1e-12


def test_module_class_controller_and_gains(tmp_path):
    text = """
[campaign]
runs = 1
duration = 12.0
[defaults]
device = "electrostatic"
scenario = "sp0.6"
[[case]]
name = "class"
controller = "controllers.electrostatic:Controller"
gains = {gamma = 5.0}
[[case]]
name = "tuned"
controller = "blf-of"
gains = {gamma = 5.0}
"""
    c = parse_campaign(text)
    a, b = (run_one(c.run_spec(i))["row"] for i in range(2))
    assert a["IAPE"] == b["IAPE"] and a["controller"] == "controllers.electrostatic:Controller"
