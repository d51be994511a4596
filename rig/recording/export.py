"""A recording's raw frames to the log formats of other CAN tools, through python-can's writers.

``.asc`` (Vector), ``.blf`` (Vector binary), ``.log`` (can-utils ``candump -l``, for
``canplayer``), ``.csv``, ``.trc`` (PEAK) and ``.mf4`` (ASAM MDF 4, needs asammdf:
``pip install 'hilrig[mf4]'``).  Frames keep their bus timestamps (epoch seconds).
"""

from __future__ import annotations

import itertools
import os
from datetime import datetime, timezone
from pathlib import Path

import can

from rig.errors import ConfigError
from rig.recording.reader import Truncation, read_messages

FORMATS = (".asc", ".blf", ".log", ".csv", ".trc", ".mf4")


def export(src: str | os.PathLike, dst: str | os.PathLike, *, channel: int | str = 0) -> int:
    """Write every raw frame of recording ``src`` to ``dst``; the format follows its suffix.

    ``channel`` is the bus channel written into the file (0: ``can0`` in a .log,
    channel 1 in an .asc): the rig's own channel names ("run1234") mean nothing
    to other tools, and MF4 stores the channel as one byte.  Returns the frame count.
    """
    dst = Path(dst)
    suffix = dst.suffix.lower()
    if suffix not in FORMATS:
        raise ConfigError(f"cannot export to {dst}: the format follows the suffix, one of "
                          f"{', '.join(FORMATS)}")
    if not dst.parent.is_dir():
        raise ConfigError(f"cannot export to {dst}: no folder {dst.parent}")
    if isinstance(channel, int) and not 0 <= channel <= 255:
        raise ConfigError(f"channel {channel} outside 0..255 (MF4 and BLF store one byte)")
    if suffix == ".mf4":
        try:
            import asammdf  # noqa: F401  python-can's MF4 writer needs it
        except ImportError:
            raise ConfigError("exporting to .mf4 needs asammdf: pip install 'hilrig[mf4]'") from None
    frames = read_messages(src, truncation=Truncation.STOP)
    first = next(frames, None)
    count = 0
    writer = can.Logger(str(dst))
    try:
        if first is not None and suffix == ".mf4":
            _date_mf4(writer, first.timestamp)
        for msg in itertools.chain(() if first is None else (first,), frames):
            msg.channel = channel
            writer.on_message_received(msg)
            count += 1
    finally:
        writer.stop()
    return count


def _date_mf4(writer: can.io.MessageWriter, t0: float) -> None:
    """Date the file by its first frame: python-can's MF4 writer takes the time it was opened
    as the file's start and stores each frame relative to it (an older recording's frames
    would land before the start).  The two attributes are its own; the export test guards them."""
    writer._mdf.header.start_time = datetime.fromtimestamp(t0, timezone.utc)  # type: ignore[attr-defined]
    writer._start_time = writer.last_timestamp = t0  # type: ignore[attr-defined]
