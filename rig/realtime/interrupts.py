"""Ctrl-C taken before a long-running part installed its own handler.

The CLI's SIGINT handler raises KeyboardInterrupt, which stops start-up code at once.
Python drops an exception raised where it cannot propagate (a ``__del__``, a weakref
callback, a finaliser the garbage collector runs), printing "Exception ignored"; a
Ctrl-C at such a moment would be lost and the run would go on.  So the handler also
counts the signal here, and each part that installs a handler of its own (the
conductor, a loop's :class:`~rig.realtime.loops.StopFlag`, the recorder) starts from it.
"""

from __future__ import annotations

import signal

taken: list[int] = []  # the signals the handler took since the command started


def handler(signum: int, _frame: object) -> None:
    """SIGINT: count it, then raise KeyboardInterrupt as Python's own handler does."""
    taken.append(signum)
    raise KeyboardInterrupt


def names() -> list[str]:
    """The signals taken so far, by name (e.g. ``["SIGINT"]``)."""
    return [signal.Signals(s).name for s in taken]
