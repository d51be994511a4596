"""The rig's child processes: start, watch, stop by PID, say which died and why."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Sequence

from rig.errors import RigError


class ChildDied(RigError):
    """A process of the rig ended before it was asked to."""


@dataclass
class Child:
    """One process of the rig, its stderr kept in a file for the post-mortem."""

    name: str
    argv: list[str]
    log_path: Path
    stdin_pipe: bool = False
    proc: subprocess.Popen | None = None
    expected_exit: bool = False
    _log: IO[bytes] | None = field(default=None, repr=False)
    _pidfd: int | None = field(default=None, repr=False)

    def start(self, env: dict[str, str] | None = None) -> "Child":
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(self.argv, stdin=subprocess.PIPE if self.stdin_pipe else subprocess.DEVNULL,
                                     stdout=self._log, stderr=subprocess.STDOUT, env=env,
                                     start_new_session=True)  # Ctrl-C reaches the parent only
        self._pidfd = os.pidfd_open(self.proc.pid)  # readable once it exits, reaped or not
        return self

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def _exited(self, timeout: float) -> bool:
        """Wait up to ``timeout`` for the process to end, without reaping it."""
        if self.proc is None or self.proc.returncode is not None or self._pidfd is None:
            return True
        return bool(select.select([self._pidfd], [], [], timeout)[0])

    def signal_group(self, sig: int) -> None:
        """``sig`` to the child's process group (its session), while its PID is still ours.

        The child is not yet reaped (a zombie at worst), so its PID, the group's ID,
        cannot belong to anyone else.
        """
        if self.proc is None or self.proc.returncode is not None:
            return
        try:
            os.killpg(self.proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def tell(self, event: dict) -> None:
        """Send one JSON line on its stdin (the recorder's events channel)."""
        if self.proc is not None and self.proc.stdin is not None and self.alive():
            try:
                self.proc.stdin.write((json.dumps(event, default=float) + "\n").encode())
                self.proc.stdin.flush()
            except (BrokenPipeError, OSError):
                pass

    def close_stdin(self) -> None:
        if self.proc is not None and self.proc.stdin is not None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass

    def stop(self, timeout: float = 5.0) -> int | None:
        """SIGINT, then SIGTERM, then SIGKILL to its process group; then SIGKILL to what is left of it."""
        if self.proc is None:
            return None
        self.expected_exit = True
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 2.0), (signal.SIGKILL, 2.0)):
            if self._exited(0):
                break
            self.signal_group(sig)
            self._exited(wait)
        self.signal_group(signal.SIGKILL)  # the leader is gone: nothing it started outlives it
        try:
            self.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            pass
        self.close_stdin()
        if self._log is not None:
            self._log.close()
        if self._pidfd is not None and self.proc.returncode is not None:
            os.close(self._pidfd)
            self._pidfd = None
        return self.proc.poll()

    def wait(self, timeout: float | None) -> int | None:
        assert self.proc is not None
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def tail(self, lines: int = 8) -> str:
        try:
            text = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])

    def why(self) -> str:
        code = self.proc.returncode if self.proc is not None else None
        if code is None:
            return "still running"
        if code < 0:
            return f"killed by {signal.Signals(-code).name}"
        return f"exit code {code}"


def rig_argv(*args: str) -> list[str]:
    """The argv that runs ``rig ARGS`` with this interpreter."""
    return [sys.executable, "-m", "rig.cli.main", *args]


def watch(children: Sequence[Child], until: "Child | Sequence[Child]", timeout: float,
          tick: "callable | None" = None) -> None:
    """Wait for ``until`` (one child, or every one of several) to exit; raise :class:`ChildDied`
    if another one dies first, or one of them fails.

    Sleeps in ``wait`` on an awaited child, waking every 0.2 s to check the others.
    """
    awaited = [until] if isinstance(until, Child) else list(until)
    deadline = time.monotonic() + timeout
    while True:
        first = awaited[0]
        if first.wait(0.2) is not None:
            if first.proc.returncode != 0 and not first.expected_exit:
                raise ChildDied(f"{first.name} (pid {first.pid}) failed: {first.why()}\n{first.tail()}")
            awaited.pop(0)
            if not awaited:
                return
            first.expected_exit = True  # done as asked: no death while the others are awaited
            continue
        for child in children:
            if child not in awaited and not child.alive() and not child.expected_exit:
                raise ChildDied(f"{child.name} (pid {child.pid}) died: {child.why()}\n{child.tail()}")
        if tick is not None:
            tick()
        if time.monotonic() > deadline:
            raise ChildDied(f"{first.name} (pid {first.pid}) did not finish within {timeout:.0f} s")
