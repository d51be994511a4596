"""``/proc``: its processes, and a process's line of ``/proc/PID/stat``, the one parse the rig's
readers of it share (the CPU meter, the bus's lock-holder report, the host's kernel threads)."""

from __future__ import annotations

import os
from pathlib import Path


def pids() -> list[int]:
    """Every process's ID now (empty without ``/proc``)."""
    try:
        return [int(name) for name in os.listdir("/proc") if name.isdigit()]
    except OSError:
        return []


def stat(pid: int) -> tuple[str, list[str]] | None:
    """``(command name, the fields after it)`` of ``pid``, the first field its state letter; None
    once it is gone. The name is in parentheses and may hold spaces and ``)``: it ends at the last."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    end = raw.rfind(")")
    return raw[raw.find("(") + 1:end], raw[end + 1:].split()
