"""rig.realtime.host: the kernel threads that hold a loop's CPU unpreempted, named in the summary."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from rig import procfs
from rig.realtime.conductor import RigSettings, RunOutcome
from rig.realtime.host import cpu_holders
from rig.realtime.summary import summary_rows

# pid -> (name, fields after it: state, ppid, ...), as rig.procfs.stat gives them
PROCS = {
    1: ("systemd", ["S", "0"]),
    2: ("kthreadd", ["S", "0"]),
    344: ("kdamond.0", ["R", "2"]),
    345: ("kdamond.1", ["S", "2"]),
    900: ("kdamond.0", ["S", "1"]),  # a user's process of that name: not a kernel thread
    901: ("python3", ["S", "1"]),
}


def _holders(procs: dict) -> list[str]:
    return cpu_holders(procs, stat=procs.get)


def test_kernel_threads_of_damon_are_counted_and_a_namesake_is_not() -> None:
    assert _holders(PROCS) == ["2 kdamond kernel threads (DAMON's page walks held a loop's CPU 0.3-1 ms; "
                               "bench/trace_wakeups.py)"]


def test_a_host_without_them_says_nothing() -> None:
    """The twin that must come out empty: only the user's namesake and ordinary processes."""
    assert _holders({pid: p for pid, p in PROCS.items() if pid not in (344, 345)}) == []
    assert cpu_holders([123456789]) == []  # a process gone before it was read


def test_the_summary_has_a_host_row_only_when_there_is_something_to_say() -> None:
    settings = RigSettings(device="hydraulic", law="bc-td", scenario="test2", duration_s=1.0, seed=0,
                           watchdog_ms=20, path=Path("x.mcap"), bus_flags=())
    assert "host" not in dict(summary_rows(RunOutcome(settings)))
    rows = dict(summary_rows(RunOutcome(settings, host=_holders(PROCS))))
    assert rows["host"].startswith("2 kdamond kernel threads")


def test_this_hosts_proc_is_read_as_a_user_would_run_it(tmp_path: Path) -> None:
    """In a process of its own, on the real /proc: whatever it finds, each line names its kind."""
    code = "import json; from rig.realtime.host import cpu_holders; print(json.dumps(cpu_holders()))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    lines = json.loads(proc.stdout)
    assert all("kernel thread" in line for line in lines)
    assert bool(lines) == any(_comm(pid).startswith("kdamond") for pid in procfs.pids())


def _comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text()
    except OSError:  # gone meanwhile
        return ""
