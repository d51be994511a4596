"""The server's per-frame path, as stages a fault injector can be slotted into.

A frame goes: client record -> checks -> :meth:`Stage.submit` -> arbitration
queue -> the bus (its bit time) -> :meth:`Stage.on_wire` -> every node.
:class:`Stage` itself passes frames through unchanged (the no-op hook).
"""

from __future__ import annotations

from typing import Any, Sequence


class Frame:
    """One frame inside the server."""

    __slots__ = ("arbitration_id", "flags", "dlc", "data", "ready", "sender", "seq",
                 "key", "sof", "eof")

    def __init__(self, arbitration_id: int, flags: int, dlc: int, data: bytes, ready: float,
                 sender: Any, seq: int, key: int) -> None:
        self.arbitration_id = arbitration_id
        self.flags = flags
        self.dlc = dlc
        self.data = data
        self.ready = ready  # when it joins arbitration (its send time)
        self.sender = sender
        self.seq = seq  # arrival order: ties at equal priority go first come, first served
        self.key = key  # arbitration priority, lower wins
        self.sof = 0.0
        self.eof = 0.0

    def __lt__(self, other: "Frame") -> bool:  # for the arbitration heap
        return (self.key, self.seq) < (other.key, other.seq)


class Stage:
    """A step of the per-frame path; this base passes every frame through.

    Subclasses (drop, delay, duplicate, corrupt, reorder, babbling node,
    bus-off) override one or both methods.
    """

    def submit(self, frame: Frame, now: float) -> Sequence[Frame]:
        """Frames to queue for arbitration in place of ``frame`` (none: dropped).

        A delay is a later ``frame.ready``; a duplicate is a second frame.
        """
        return (frame,)

    def on_wire(self, frame: Frame) -> Frame | None:
        """The frame as the receivers see it after its transmission (None: lost)."""
        return frame

