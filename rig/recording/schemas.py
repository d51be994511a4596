"""Protobuf schemas of a recording, built at run time from descriptors.

No ``protoc`` is needed: each schema is a ``FileDescriptorProto`` assembled
here, so the MCAP file carries its own ``FileDescriptorSet`` and any tool that
reads protobuf from MCAP (Rerun, Foxglove) decodes it.  Fixed schemas: the raw
CAN frame, rig events and timing statistics.  Decoded signals get one message
type per DBC message, one ``double`` field per signal, generated from the
device's protocol.
"""

from __future__ import annotations

import keyword
import re
from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import Message

from rig.errors import RecordingError

PACKAGE = "hilrig"
_F = descriptor_pb2.FieldDescriptorProto

RAW_FRAME = (
    ("timestamp_ns", _F.TYPE_UINT64),  # bus timestamp, integer ns since the epoch
    ("arbitration_id", _F.TYPE_UINT32),
    ("is_extended_id", _F.TYPE_BOOL),
    ("is_remote_frame", _F.TYPE_BOOL),
    ("is_error_frame", _F.TYPE_BOOL),
    ("is_fd", _F.TYPE_BOOL),
    ("bitrate_switch", _F.TYPE_BOOL),
    ("error_state_indicator", _F.TYPE_BOOL),
    ("dlc", _F.TYPE_UINT32),
    ("data", _F.TYPE_BYTES),
    ("channel", _F.TYPE_STRING),
    ("is_rx", _F.TYPE_BOOL),
)

RIG_EVENT = (
    ("time_ns", _F.TYPE_UINT64),
    ("kind", _F.TYPE_STRING),       # start, stop, settings, fault, exit, ...
    ("source", _F.TYPE_STRING),     # the process or node that reported it
    ("text", _F.TYPE_STRING),
    ("detail_json", _F.TYPE_STRING),
)

_US = _F.TYPE_DOUBLE
TIMING_STATS = (
    ("time_ns", _F.TYPE_UINT64),
    ("scope", _F.TYPE_STRING),      # "window" or "run"
    ("source", _F.TYPE_STRING),     # "recorder" (passive) or the process that measured
    ("device", _F.TYPE_STRING),     # empty for bus-wide figures
    ("window_start_ns", _F.TYPE_UINT64),
    ("window_end_ns", _F.TYPE_UINT64),
    ("frames", _F.TYPE_UINT64),
    ("bus_load", _F.TYPE_DOUBLE),       # fraction, without stuff bits (lower bound)
    ("bus_load_worst", _F.TYPE_DOUBLE),  # fraction, worst-case stuffing (upper bound)
    ("sensor_frames", _F.TYPE_UINT64),
    ("command_frames", _F.TYPE_UINT64),
    ("period_p50_us", _US), ("period_p99_us", _US), ("period_max_us", _US),
    ("jitter_p99_us", _US), ("jitter_max_us", _US),
    ("round_trip_p50_us", _US), ("round_trip_p99_us", _US), ("round_trip_max_us", _US),
    ("tick_lateness_p50_us", _US), ("tick_lateness_p99_us", _US),
    ("tick_lateness_p999_us", _US), ("tick_lateness_max_us", _US),
    ("deadline_misses", _F.TYPE_UINT64),
    ("e2e_errors", _F.TYPE_UINT64),
    ("lost_frames", _F.TYPE_UINT64),
)
TIMING_FIELDS = frozenset(name for name, _ in TIMING_STATS)


@dataclass(frozen=True)
class Schema:
    """A protobuf message type and the bytes MCAP stores for it."""

    name: str            # fully qualified, e.g. "hilrig.CanFrame"
    cls: type[Message]
    data: bytes          # serialized FileDescriptorSet
    fields: tuple[str, ...]


def proto_identifier(name: str) -> str:
    """``name`` made a valid protobuf identifier (DBC names usually already are)."""
    ident = re.sub(r"\W", "_", name)
    if not ident or ident[0].isdigit() or keyword.iskeyword(ident):
        ident = "_" + ident
    return ident


def _build(package: str, file_name: str,
           messages: Sequence[tuple[str, Sequence[tuple[str, int]]]]) -> dict[str, Schema]:
    fdp = descriptor_pb2.FileDescriptorProto(name=file_name, package=package, syntax="proto3")
    for msg_name, fields in messages:
        mdp = fdp.message_type.add(name=msg_name)
        for number, (field, ftype) in enumerate(fields, start=1):
            mdp.field.add(name=field, number=number, type=ftype, label=_F.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()  # own pool: no clash with other runtime schemas
    try:
        pool.Add(fdp)
    except TypeError as exc:  # duplicate field names and the like
        raise RecordingError(f"cannot build protobuf schema {file_name}: {exc}") from exc
    fds = descriptor_pb2.FileDescriptorSet(file=[fdp]).SerializeToString()
    out = {}
    for msg_name, fields in messages:
        full = f"{package}.{msg_name}"
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(full))
        out[msg_name] = Schema(full, cls, fds, tuple(f for f, _ in fields))
    return out


@lru_cache(maxsize=None)
def rig_schemas() -> dict[str, Schema]:
    """The fixed schemas: ``CanFrame``, ``RigEvent``, ``TimingStats``."""
    return _build(PACKAGE, "hilrig/rig.proto",
                  [("CanFrame", RAW_FRAME), ("RigEvent", RIG_EVENT), ("TimingStats", TIMING_STATS)])


@lru_cache(maxsize=None)
def signal_schemas(device: str, messages: tuple[tuple[str, tuple[str, ...]], ...]
                   ) -> dict[str, Schema]:
    """One message type per DBC message of ``device``, fields = its signals as doubles.

    ``messages`` is ``((message_name, (signal, ...)), ...)``; keys of the result
    are the message names as given.
    """
    built = _build(f"{PACKAGE}.signals.{proto_identifier(device)}",
                   f"hilrig/signals/{proto_identifier(device)}.proto",
                   [(proto_identifier(m), [(proto_identifier(s), _F.TYPE_DOUBLE) for s in sigs])
                    for m, sigs in messages])
    return {m: built[proto_identifier(m)] for m, _ in messages}
