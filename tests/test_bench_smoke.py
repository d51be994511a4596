"""Every benchmark runs in its quick mode and prints its figures; ``rig bench`` finds and runs them.

A smoke test checks that a benchmark runs and prints its table, not that this machine met a goal
in a few seconds: the goals are the benchmarks' own (printed; ``--check`` where a script has it).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import timeout_scale
from rig.cli import bench as rig_bench

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "bench"
# A deadline for a run that takes 2-20 s here, 10x that with other jobs on the cores: only a
# benchmark that hangs misses it (HILRIG_TEST_TIMEOUT_SCALE scales it for a slower machine).
RUN_S = 240.0
# name -> (arguments instead of the quick mode's, a figure line its output must hold)
CASES: dict[str, tuple[tuple[str, ...], str]] = {
    "bus": (("--short", "--rounds", "1", "--scale", "0.2"), r"round trip\s+p50\s+[\d.]+"),
    "codec": ((), r"HYD_Sensors\s+0x181\s+7\s+[\d.]+"),
    "recorder": ((), r"recorder write rate.*\s\d+"),
    "hydraulic": ((), r"hydraulic device step\+sense:\s+[\d.]+ us/tick"),
    "gyro": ((), r"Device\.step\(\)\+sense\(\)\s+[\d.]+"),
    "electrostatic": ((), r"device step\+sense\s+[\d.]+"),
    "clock": (("--seconds", "0.4", "--rounds", "1"), r"clock SCHED_OTHER \(wake-ups\)\s+[\d.]+\s+[\d.]+"),
    "soak": (("--seconds", "3"), r"frames on the bus \d+, recorded \d+[\s\S]*goals: .*RSS growth"),
    "rig": (("--seconds", "2", "--rounds", "1", "--devices", "hydraulic", "--timing", "ideal"),
            r"rig hydraulic\s+\d+\s+[\d.]+\s+[\d.]+\s+[\d.]+\s+0"),
    "tune": (("--budget", "10"), r"evaluations per CPU second\s+[\d.]+"),
    # the lockstep table has its own test (test_bench_lockstep.py)
    "campaign": (("--runs", "4", "--no-lockstep"), r"2 workers\s+[\d.]+\s+[\d.]+\s+[\d.]+%"),
    "memory": (("--duration", "4", "--every", "1"), r"baseline: python -c 'import can, numpy'\s+[\d.]+ MB"),
    "stall": ((), r"round 0\s+20\s+\S+\s+\S+[\s\S]*goal fail-safe within watchdog \+ 1 tick"),
    "tick": (("--ticks", "100", "--rounds", "1"), r"\n  total\s+[\d.]+ us x\s*[\d.]+"),
}
# needs a kernel with vcan: run inside the QEMU guest by .ci/vcan/run-group.sh --bench
GUEST_ONLY = {"vcan"}


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))


def test_every_bench_script_has_a_case() -> None:
    assert set(rig_bench.available(BENCH)) == set(CASES) | GUEST_ONLY


@pytest.mark.parametrize("name", sorted(CASES))
def test_quick_mode_prints_its_figures(name: str) -> None:
    extra, figure = CASES[name]
    # bus, clock, rig, soak, memory: shorter still than their quick mode (the table is the same)
    argv = rig_bench.command(BENCH, name, short=not extra) + list(extra)
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=RUN_S * timeout_scale(),
                          env=_env(), cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-1500:] + proc.stderr[-1500:]
    assert re.search(figure, proc.stdout), proc.stdout[-2000:]


def test_rig_bench_runs_a_named_benchmark_through_the_cli() -> None:
    proc = subprocess.run([sys.executable, "-m", "rig.cli.main", "bench", "codec", "--short"],
                          capture_output=True, text=True, timeout=RUN_S * timeout_scale(), env=_env(),
                          cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    assert "=== codec: " in proc.stdout and "--number 100" in proc.stdout
    assert re.search(CASES["codec"][1], proc.stdout)


@pytest.mark.parametrize("argv, code, text", [
    (["bench", "--list"], 0, "clock"),
    (["bench", "nosuch"], 2, "unknown benchmark(s) nosuch"),
])
def test_rig_bench_lists_and_refuses_unknown_names(argv: list[str], code: int, text: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "rig.cli.main", *argv], capture_output=True,
                          text=True, timeout=RUN_S * timeout_scale(), env=_env(), cwd=REPO)
    assert proc.returncode == code
    assert text in proc.stdout + proc.stderr


def test_bench_dir_missing_says_where_it_looked(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("HILRIG_BENCH_DIR", str(tmp_path / "none"))
    with pytest.raises(rig_bench.ConfigError, match="none"):
        rig_bench.bench_dir()
