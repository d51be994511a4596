"""bench/trace_wakeups.py: a real-time task's wake-up latency and who held its CPU, from a trace."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

import trace_wakeups  # noqa: E402

# the kernel's format (tracefs "trace", trace_clock mono); the controller is SCHED_FIFO 59 (prio 40)
TRACE = """\
# tracer: nop
          <idle>-0       [001] d..2. 100.000000: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=kdamond.0 next_pid=344 next_prio=120
         python3-7774    [000] d..2. 100.000100: sched_wakeup: comm=python3 pid=7775 prio=40 target_cpu=001
       kdamond.0-344     [001] d..2. 100.000700: sched_switch: prev_comm=kdamond.0 prev_pid=344 prev_prio=120 prev_state=R+ ==> next_comm=python3 next_pid=7775 next_prio=40
         python3-7775    [001] d..2. 100.000760: sched_switch: prev_comm=python3 prev_pid=7775 prev_prio=40 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120
          <idle>-0       [001] dNh2. 100.001090: sched_wakeup: comm=python3 pid=7775 prio=40 target_cpu=001
          <idle>-0       [001] d..2. 100.001100: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=python3 next_pid=7775 next_prio=40
         python3-7775    [001] d..2. 100.001150: sched_switch: prev_comm=python3 prev_pid=7775 prev_prio=40 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120
          <idle>-0       [000] d..2. 100.001200: sched_wakeup: comm=bash pid=9000 prio=120 target_cpu=000
          <idle>-0       [000] d..2. 100.001900: sched_switch: prev_comm=swapper/0 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=bash next_pid=9000 next_prio=120
"""


def test_a_wait_behind_a_kernel_thread_is_measured_and_named() -> None:
    tasks = trace_wakeups.analyse(TRACE.splitlines(), over_us=300)
    assert set(tasks) == {7775}  # the fair-class bash waited 700 us too: not a loop, not reported
    task = tasks[7775]
    assert [round(w) for w in task.waits_us] == [600, 10]
    assert dict(task.blamed) == {"kdamond.0": 1}
    text = trace_wakeups.report(tasks, 300, min_wakeups=1)
    assert "python3-7775 (SCHED_FIFO 59): 2 wake-ups" in text and "1 behind kdamond.0 (mean 600 us)" in text


def test_a_wait_under_the_bound_names_nobody() -> None:
    """The twin that must not name a holder: the same trace with the bound above the long wait."""
    task = trace_wakeups.analyse(TRACE.splitlines(), over_us=700)[7775]
    assert not task.blamed and "behind" not in trace_wakeups.report({7775: task}, 700, min_wakeups=1)


def test_the_cli_reads_a_saved_trace(tmp_path: Path) -> None:
    saved = tmp_path / "trace.txt"
    saved.write_text(TRACE)
    proc = subprocess.run([sys.executable, str(REPO / "bench" / "trace_wakeups.py"), "--trace", str(saved),
                           "--min-wakeups", "1"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "1 behind kdamond.0" in proc.stdout


_FIFO_SLEEPER = """
import os, time
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
for _ in range(300):
    time.sleep(0.001)
"""


@pytest.mark.realtime
@pytest.mark.skipif(os.geteuid() != 0 or not Path("/sys/kernel/tracing").is_dir(),
                    reason="recording the scheduler trace needs root and tracefs")
def test_the_script_records_a_sched_fifo_sleeper_as_the_kernel_sees_it(tmp_path: Path) -> None:
    """The live path: tracefs mounted if need be, the events on while the command runs, the
    trace read back and the tracing state put back."""
    proc = subprocess.run([sys.executable, str(REPO / "bench" / "trace_wakeups.py"), "--min-wakeups", "250",
                           "--buffer-kb", "4096", "--", sys.executable, "-c", _FIFO_SLEEPER],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert re.search(r"\(SCHED_FIFO 50\): (\d+) wake-ups", proc.stdout), proc.stdout
    assert int(re.search(r"\(SCHED_FIFO 50\): (\d+) wake-ups", proc.stdout).group(1)) >= 300
