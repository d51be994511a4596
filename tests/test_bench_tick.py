"""bench/bench_tick.py runs in its quick mode and prints every part of the tick, each device.

No timing bound: the figures are this machine's, the test checks that each is measured and printed.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import PACKAGES, timeout_scale

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "bench" / "bench_tick.py"
sys.path.insert(0, str(REPO / "bench"))
import bench_tick  # noqa: E402

# each runs the benchmark in a process of its own for seconds of CPU
pytestmark = pytest.mark.slow

# a run of a few seconds here, ten times that with other jobs on the cores: only a hang misses it
RUN_S = 240.0
FIGURE = r"-?[\d.]+ us x\s*-?[\d.]+"  # a tiny part may come out below 0: the wrappers' error


def _run(*args: str) -> str:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    proc = subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          timeout=RUN_S * timeout_scale(), env=env, cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return proc.stdout


def test_quick_mode_prints_every_part_of_every_device() -> None:
    out = _run("--short", "--ticks", "150")
    for dev in bench_tick.DEVICES:
        assert len(re.findall(rf"^round \d {dev} .*baseline", out, re.M)) == 2, out  # 2 rounds, each printed
    for part in (*bench_tick.PARTS, "total"):
        row = re.search(rf"^  {re.escape(part)}\s+(.*)$", out, re.M)
        assert row is not None, f"no row {part!r}:\n{out}"
        assert len(re.findall(FIGURE, row.group(1))) == len(bench_tick.DEVICES), row.group(0)
    assert re.search(r"^  baseline\s+[\d.]+ us", out, re.M), out


def test_compare_runs_the_other_tree_alternating(tmp_path) -> None:
    other = tmp_path / "other"  # another checkout: a copy of this one's packages
    for pkg in PACKAGES:
        shutil.copytree(REPO / pkg, other / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    out = _run("--compare", str(other), "--ticks", "100", "--rounds", "2", "--devices", "gyro")
    assert out.count(f"[{REPO.name}] round 0 gyro") == 2, out  # 2 rounds x 2 trees, one process each
    assert out.count("[other] round 0 gyro") == 2, out
    # each child runs its own tree's code, not the script's (the check that can fail: it did not)
    assert out.count("[other] load average") == 2 and f"code from {other}\n" in out, out
    assert f"[{REPO.name}] " in out and f"code from {REPO}\n" in out, out
    assert re.search(r"gyro\s+plant [\d.]+->[\d.]+ .* total [\d.]+->[\d.]+", out), out
