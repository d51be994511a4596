"""``.mcap`` for python-can's ``can.Logger`` / ``can.LogReader`` (``can.io`` entry points).

Registered in pyproject.toml under ``can.io.message_writer`` and
``can.io.message_reader``, so ``python -m can.logger -f x.mcap`` and
``python -m can.player x.mcap`` work.  The writer writes the raw channel
only (no DBC is known to python-can); the reader yields the raw channel.
"""

from __future__ import annotations

import logging
import os
from typing import Any, Iterator

import can
from can.io.generic import MessageReader, MessageWriter

from rig.errors import RecordingError
from rig.recording.reader import Truncation, read_messages
from rig.recording.writer import McapRecorder

log = logging.getLogger(__name__)


class McapWriter(MessageWriter):
    """A python-can message writer to a hilrig MCAP recording (raw frames)."""

    def __init__(self, file: str | os.PathLike, append: bool = False, **config: Any) -> None:
        # python-can's logger passes its extra ``--key=value`` bus settings to
        # every writer: name the ones ignored instead of failing on them
        if config:
            log.info("McapWriter ignores settings %s", sorted(config))
        if append:
            raise RecordingError(f"cannot append to MCAP recording {file}: write a new file")
        if not isinstance(file, (str, os.PathLike)):
            raise RecordingError("McapWriter needs a file path, not a file object")
        self._recorder = McapRecorder(file).open()

    def on_message_received(self, msg: can.Message) -> None:
        self._recorder.write_frame(msg)

    def file_size(self) -> int:
        return os.path.getsize(self._recorder.path)

    def stop(self) -> None:
        self._recorder.close()


class McapReader(MessageReader):
    """A python-can message reader of the raw frames of a hilrig MCAP recording.

    A file cut short by a crash is read up to the damage (with a warning).
    """

    def __init__(self, file: str | os.PathLike, **config: Any) -> None:
        if config:
            log.info("McapReader ignores settings %s", sorted(config))
        if not isinstance(file, (str, os.PathLike)):
            raise RecordingError("McapReader needs a file path, not a file object")
        self.file = os.fspath(file)

    def __iter__(self) -> Iterator[can.Message]:
        return read_messages(self.file, truncation=Truncation.STOP)

    def stop(self) -> None:
        """Nothing stays open between iterations."""
