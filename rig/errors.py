"""The rig's exception tree.

Every error the rig raises on purpose is a :class:`RigError`, so the CLI can
print ``error: ...`` for it and a traceback only with ``--debug``.  Driver
errors (python-can, mcap, OS) are wrapped with ``raise ... from``.  Bus
errors are python-can's too (:class:`can.CanError`), so code written for any
python-can interface catches them.
"""

from __future__ import annotations

import can


class RigError(Exception):
    """Base of every error the rig raises on purpose."""


class ConfigError(RigError, ValueError):
    """A bad setting: CLI value, environment, scenario file, parameter."""


class BusError(RigError, can.CanError):
    """A bus that cannot be opened, or failed while in use."""


class BusOpenError(BusError, can.CanInitializationError):
    """A bus that cannot be opened (python-can's ``CanInitializationError``)."""


class BusDeadError(BusError, can.CanOperationError):
    """A send or receive on a bus that went away (python-can's ``CanOperationError``)."""


class FrameError(RigError, ValueError):
    """A frame that cannot be sent or decoded (invalid ID, DLC, payload)."""

    def __init__(self, message: str, frame_id: int | None = None) -> None:
        super().__init__(message)
        self.frame_id = frame_id


class UnknownFrameError(FrameError, KeyError):
    """A frame ID that the protocol does not define."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class RangeError(FrameError):
    """A physical value outside its signal's range, in strict mode."""


class RecordingError(RigError):
    """A recording that cannot be written, read or recovered."""
