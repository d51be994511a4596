"""A stop from the terminal waits while this process holds the bus lock.

Every send, join and leave, and in ``bitrate`` timing a receiver's sync, holds one lock
(``flock`` on the channel's bus file, :mod:`rig.bus.embedded.direct`). Ctrl-Z (SIGTSTP)
stops a process wherever it is: stopped while it holds that lock, it would stop every
member of the bus until it is continued. Where SIGTSTP has its default action, the C
path (``_fast.defer_job_stop``) catches it and, once the process's last bus lock is let
go (a few microseconds later), raises it again at its default action: the process stops as
it would have (and, as by the default, not in an orphaned process group), then takes the
handler back when continued; a program with a SIGTSTP handler of its own keeps it. A thread
waiting for the lock counts as holding it (the lock may be granted as the stop comes): its
process stops once it has had its turn, microseconds unless another holder is itself stopped. SIGSTOP (``kill -STOP``, a debugger) cannot be
caught: such a stop still holds the bus. Without the C module nothing is deferred.
"""

from __future__ import annotations

import contextlib
import fcntl
from typing import Any, Iterator


def defer(fast: Any) -> bool:
    """Defer a terminal stop while this process holds a bus lock; whether it is (C path only)."""
    return fast is not None and fast.defer_job_stop()


@contextlib.contextmanager
def locked(fd: int, fast: Any) -> Iterator[None]:
    """``flock(fd)`` for the block, counted so that a terminal stop waits for its end."""
    if fast is not None:
        fast.hold()
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # EINTR is retried by Python (PEP 475)
    except BaseException:
        if fast is not None:
            fast.let_go()
        raise
    try:
        yield
    finally:
        unlock(fd, fast)


def unlock(fd: int, fast: Any) -> None:
    """Let go of a lock taken by :func:`locked`, or by the C path that returned holding it."""
    fcntl.flock(fd, fcntl.LOCK_UN)
    if fast is not None:
        fast.let_go()
