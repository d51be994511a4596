"""Received frames as python-can messages: built by the C parser or by can.Message.__init__.

:class:`EmbeddedMessage` is what the embedded bus hands out; ``timestamp`` is
the end of the frame's bus slot and ``sof_timestamp`` its start of frame.
"""

from __future__ import annotations

import functools
import inspect
from typing import Any

import can

from rig.bus.embedded import wire


class EmbeddedMessage(can.Message):
    """A received frame with its start-of-frame bus time as well."""

    __slots__ = ("sof_timestamp",)


# can.Message's parameters in python-can 4's order.  Twelve keywords cost four times
# what positional arguments do, on every received frame; if a python-can release
# reorders them, the keywords are used instead.
MESSAGE_ARGS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame",
                 "is_error_frame", "channel", "dlc", "data", "is_fd", "is_rx", "bitrate_switch",
                 "error_state_indicator")


def message_factory() -> Any:
    if tuple(inspect.signature(can.Message.__init__).parameters)[1:13] == MESSAGE_ARGS:
        return EmbeddedMessage
    return lambda *args: EmbeddedMessage(**dict(zip(MESSAGE_ARGS, args)))


new_message = message_factory()


def c_parser() -> Any:
    """The C parser of FRAME records (``_fast.Parser``), or None.

    None where :func:`wire.fast_module` gives none, or where this python-can's
    Message has other fields than the ones it fills.
    """
    fast = wire.fast_module()
    return None if fast is None else _parser(fast)


@functools.cache
def _parser(fast: Any) -> Any:
    try:
        return fast.Parser(EmbeddedMessage)
    except ValueError:  # a python-can whose Message has other fields
        return None


def from_record(channel: Any, flags: int, dlc: int, aid: int, sof: float, eof: float,
             payload: bytes) -> EmbeddedMessage:
    """The received frame of a FRAME record."""
    if flags:
        msg = new_message(eof, aid, flags & wire.EXT != 0, flags & wire.RTR != 0, False,
                           channel, dlc, payload, flags & wire.FD != 0, not flags & wire.OWN,
                           flags & wire.BRS != 0, flags & wire.ESI != 0)
    else:  # a classic data frame with an 11-bit ID, most frames: constants save 2,000
        # of a send+receive's ~50,000 instructions (callgrind)
        msg = new_message(eof, aid, False, False, False, channel, dlc, payload, False, True,
                           False, False)
    msg.sof_timestamp = sof
    return msg
