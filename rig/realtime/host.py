"""Kernel threads on this host that hold a CPU in sections no priority preempts.

Found with the kernel's scheduler trace (``bench/trace_wakeups.py``, docs/benchmarks.md): a
SCHED_FIFO loop woken on a CPU where one of them runs waits until it leaves its section.  The
rig names them in its summary, so a user reading the misses knows what they stand on; it does
not move or stop them (they are the system's).
"""

from __future__ import annotations

from typing import Callable, Iterable

from rig import procfs

KTHREADD = 2  # every kernel thread's parent
# name prefix -> what the trace showed it doing to a loop
HOLDERS = {
    "kdamond": "DAMON's page walks held a loop's CPU 0.3-1 ms",
}


def cpu_holders(pids: Iterable[int] | None = None,
                stat: Callable[[int], tuple[str, list[str]] | None] = procfs.stat) -> list[str]:
    """One line per kind of such kernel thread running now; empty where there is none.

    A kernel thread is a child of kthreadd: a user's process named like one is not counted.
    """
    count: dict[str, int] = {}
    for pid in procfs.pids() if pids is None else pids:
        st = stat(pid)
        if st is None or len(st[1]) < 2 or st[1][1] != str(KTHREADD):
            continue
        for prefix in HOLDERS:
            if st[0].startswith(prefix):
                count[prefix] = count.get(prefix, 0) + 1
    return [f"{n} {prefix} kernel thread{'s' if n > 1 else ''} ({HOLDERS[prefix]}; bench/trace_wakeups.py)"
            for prefix, n in count.items()]
