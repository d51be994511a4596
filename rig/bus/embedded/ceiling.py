"""The bus lock's priority ceiling: a node on the normal scheduler holds the lock at SCHED_FIFO.

Every sender of the embedded bus takes one lock (``flock`` on the channel's bus
file, :mod:`rig.bus.embedded.direct`), and so does a member joining or leaving and,
in ``bitrate`` timing, a receiver syncing.  ``flock`` knows no priority
inheritance: a node on the normal scheduler (a python-canopen master, ``can.logger``,
a user's script) preempted while it holds the lock keeps the real-time loops of every
board waiting for as long as the fair scheduler keeps it off its CPU: milliseconds
when the cores are shared.  The ceiling protocol bounds that wait to the critical
section itself: such a thread runs at SCHED_FIFO :data:`DEFAULT` (above every loop of
the rig: controller 59, device 60, bus server and SYNC producer 61) from just before
it takes the lock until it has let go, then goes back to its own policy.

A thread already at SCHED_FIFO or SCHED_RR keeps its priority: the loops hold the lock
for microseconds, and a syscall pair per send would cost them more than it saves.  A
process that says its threads run real-time (:func:`declare_realtime`, as the rig's loops
do when they take SCHED_FIFO) skips even the check.  Where the process may not use
SCHED_FIFO (no CAP_SYS_NICE, RLIMIT_RTPRIO below the ceiling), nothing changes: its loops
then run on the fair scheduler too.  ``HILRIG_LOCK_CEILING`` sets the priority (1-99),
``0`` turns the boost off, and so does :func:`set_priority` ``(0)`` (the rig's processes
under ``--realtime off``: no SCHED_FIFO at all).  The raise and the return cost about 8 us
a send here, for a process on the normal scheduler only.
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterator

from rig.bus.embedded import wire
from rig.errors import ConfigError

CEILING_ENV = "HILRIG_LOCK_CEILING"
DEFAULT = 70
_RT_POLICIES = frozenset(getattr(os, name) for name in ("SCHED_FIFO", "SCHED_RR") if hasattr(os, name))
_RESET_ON_FORK = getattr(os, "SCHED_RESET_ON_FORK", 0)
_denied = False  # SCHED_FIFO refused once: refused for the process's life, so not asked again
_prio: int | None = None  # the process's ceiling; None: read from the environment on first use
_realtime = False  # the process's threads run at SCHED_FIFO already (declare_realtime)


def priority() -> int:
    """The ceiling priority from :data:`CEILING_ENV` (default :data:`DEFAULT`); 0: no boost."""
    raw = os.environ.get(CEILING_ENV, "").strip()
    if not raw:
        return DEFAULT
    try:
        value = int(raw)
    except ValueError:
        raise ConfigError(f"{CEILING_ENV}={raw!r} is not an integer (0 turns the boost off, 1-99 sets it)") from None
    if not 0 <= value <= 99:
        raise ConfigError(f"{CEILING_ENV}={value} is outside 0-99 (SCHED_FIFO priorities are 1-99)")
    return value


def current() -> int:
    """This process's ceiling: :func:`set_priority`'s, else :func:`priority`'s (read once)."""
    global _prio
    if _prio is None:
        _prio = priority()
    return _prio


def set_priority(prio: int) -> None:
    """Set this process's ceiling (0: off), for the Python and the C path alike."""
    global _prio
    if not 0 <= prio <= 99:
        raise ValueError(f"lock ceiling {prio} is outside 0-99")
    _prio = prio
    tell(wire.fast_module())


def declare_realtime(flag: bool) -> None:
    """Say that this process's threads run at SCHED_FIFO (True) or no longer (False)."""
    global _realtime
    _realtime = flag
    tell(wire.fast_module())


def tell(fast: object | None) -> None:
    """Hand the process's ceiling to the C path (``rig.bus.embedded._fast``), if it is built."""
    if fast is not None:
        fast.set_ceiling(0 if _realtime else current())


@contextlib.contextmanager
def boosted() -> Iterator[bool]:
    """Run the block at SCHED_FIFO :func:`current` if this thread is on the normal scheduler
    and may; yields whether it was raised."""
    global _denied
    if _realtime or _denied or not hasattr(os, "sched_setscheduler"):
        yield False
        return
    prio = current()
    if prio <= 0:
        yield False
        return
    try:
        policy = os.sched_getscheduler(0)
    except OSError:
        yield False
        return
    if policy & ~_RESET_ON_FORK in _RT_POLICIES:
        yield False
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except PermissionError:
        _denied = True
        yield False
        return
    except OSError:
        yield False
        return
    try:
        yield True
    finally:
        os.sched_setscheduler(0, policy, os.sched_param(0))
