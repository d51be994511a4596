"""bench/trace_wakeups.py: a real-time task's wake-up latency and who held its CPU, from a trace."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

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
