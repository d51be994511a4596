"""A process's line of ``/proc/PID/stat``: the one parse the rig's readers of it share (the CPU
meter, the bus's lock-holder report)."""

from __future__ import annotations

from pathlib import Path


def stat(pid: int) -> tuple[str, list[str]] | None:
    """``(command name, the fields after it)`` of ``pid``, the first field its state letter; None
    once it is gone. The name is in parentheses and may hold spaces and ``)``: it ends at the last."""
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    end = raw.rfind(")")
    return raw[raw.find("(") + 1:end], raw[end + 1:].split()
