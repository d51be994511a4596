"""Recording every CAN frame to MCAP (protobuf schemas), reading and recovering it.

Public API: :class:`McapRecorder`, :class:`Compression`, :func:`iter_recorded`,
:func:`read_messages`, :func:`recover`, :class:`Truncation`, :func:`record`
(the passive recorder node) and the topic names.
"""

from rig.recording.reader import (Recorded, Truncation, iter_recorded, read_messages,
                                  recover)
from rig.recording.signals import SignalDecoders, parse_devices
from rig.recording.topics import EVENTS_TOPIC, RAW_TOPIC, TIMING_TOPIC, signal_topic
from rig.recording.writer import Compression, McapRecorder

__all__ = ["Compression", "EVENTS_TOPIC", "McapRecorder", "RAW_TOPIC", "Recorded",
           "SignalDecoders", "TIMING_TOPIC", "Truncation", "iter_recorded", "parse_devices",
           "read_messages", "recover", "signal_topic"]
