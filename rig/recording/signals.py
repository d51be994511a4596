"""Which frames a recording decodes, and into which protobuf message type.

Built from the devices' protocols (``rig.protocol.load_protocol``), or from
any codec objects with ``name``, ``frame_id``, signal names and
``decode(data) -> dict``.  A frame that does not decode (unknown ID, bad DLC)
simply has no decoded message: its raw frame is always recorded.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Protocol, Sequence

from rig import devices
from rig.errors import ConfigError, FrameError
from rig.recording.schemas import Schema, signal_schemas
from rig.recording.topics import signal_topic

DEVICES = devices.BUILTIN_NAMES
DEFAULT_NODES = devices.default_node_ids()
ROLES = ("sensors", "command", "status", "heartbeat", "emcy", "nmt")


class Codec(Protocol):
    """What the recorder needs of a frame codec."""

    name: str

    def decode(self, data: bytes) -> Mapping[str, float]: ...


@dataclass(frozen=True)
class Decoded:
    """One decodable frame ID: its device, codec, role and protobuf schema."""

    device: str
    role: str
    frame_id: int
    codec: Codec
    signals: tuple[str, ...]   # signal names, in the order of ``schema.fields``
    schema: Schema

    @property
    def topic(self) -> str:
        return signal_topic(self.device, self.codec.name)

    def channel_metadata(self) -> dict[str, str]:
        """What other tools need to read the decoded channel: IDs, units, value tables (JSON)."""
        units = getattr(self.codec, "units", {})
        choices = getattr(self.codec, "choices", {})
        fields = dict(zip(self.signals, self.schema.fields))
        return {"device": self.device, "role": self.role, "frame_id": f"0x{self.frame_id:03X}",
                "message": self.codec.name, "dbc": f"{self.device}.dbc",
                "units": json.dumps({fields[s]: units.get(s, "") for s in self.signals}),
                "value_tables": json.dumps({fields[s]: {str(k): v for k, v in choices[s].items()}
                                            for s in self.signals if s in choices})}


def codec_frame_id(codec: Any) -> int:
    """The arbitration ID of a codec (``frame_id``, as rig.protocol names it)."""
    for attr in ("frame_id", "arbitration_id", "id"):
        value = getattr(codec, attr, None)
        if isinstance(value, int):
            return value
    raise ConfigError(f"codec {getattr(codec, 'name', codec)!r} has no frame_id")


def codec_signals(codec: Any) -> tuple[str, ...]:
    """The signal names of a codec."""
    names = getattr(codec, "signal_names", None)
    if names is None:
        names = [getattr(s, "name", s) for s in getattr(codec, "signals", ())]
    return tuple(str(n) for n in names)


def parse_devices(spec: str | Iterable[str] | Mapping[str, int] | None) -> dict[str, int]:
    """Device names to node IDs from ``"hydraulic,gyro:5"``, a list or a mapping.

    ``None`` means all three devices at their default node IDs.
    """
    if spec is None:
        return dict(DEFAULT_NODES)
    if isinstance(spec, Mapping):
        items = [(str(k), int(v)) for k, v in spec.items()]
    else:
        parts = spec.split(",") if isinstance(spec, str) else list(spec)
        items = []
        for part in (p.strip() for p in parts):
            if not part:
                continue
            name, _, node = part.partition(":")
            spec = devices.get(name)  # ConfigError naming the known ones
            try:
                items.append((name, int(node, 0) if node else spec.node_id))
            except ValueError:
                raise ConfigError(f"bad node ID {node!r} for device {name}") from None
    for name, node in items:
        if not 1 <= node <= 127:
            raise ConfigError(f"node ID {node} of device {name} outside 1..127")
    return dict(items)


class SignalDecoders:
    """Frame ID -> :class:`Decoded`, for the devices on the bus."""

    def __init__(self, entries: Sequence[Decoded], databases: Mapping[str, Any] | None = None) -> None:
        self.by_id: dict[int, Decoded] = {}
        # device -> cantools Database with the IDs in use: attached to recordings as DBC text
        self.databases: dict[str, Any] = dict(databases or {})
        for entry in entries:
            # the first device keeps a shared ID (NMT 0x000 addresses every node)
            self.by_id.setdefault(entry.frame_id, entry)

    @classmethod
    def from_codecs(cls, device: str, codecs: Mapping[str, Codec]) -> "SignalDecoders":
        """From ``role -> codec`` of one device."""
        return cls(_entries(device, codecs))

    @classmethod
    def for_devices(cls, devices: Mapping[str, int]) -> "SignalDecoders":
        """From ``rig.protocol`` for each ``device -> node_id``."""
        from rig.protocol import load_protocol  # optional at import: raw recording needs none

        entries: list[Decoded] = []
        databases: dict[str, Any] = {}
        for device, node in devices.items():
            proto = load_protocol(device, node_id=node)
            codecs = {role: getattr(proto, role) for role in ROLES if hasattr(proto, role)}
            entries += _entries(device, codecs)
            databases[device] = proto.database
        return cls(entries, databases)

    @classmethod
    def from_dbc(cls, device: str, dbc_path: str | os.PathLike) -> "SignalDecoders":
        """From a DBC file through cantools' generic decoder (any DBC; slower than rig.protocol)."""
        import cantools  # only this path needs it

        try:
            db = cantools.database.load_file(os.fspath(dbc_path))
        except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
            raise ConfigError(f"cannot load DBC {dbc_path}: {exc}") from exc
        codecs = {_role(m.name): DbcCodec(m) for m in db.messages}
        return cls(_entries(device, codecs), {device: db})

    def entries(self) -> list[Decoded]:
        return list(self.by_id.values())

    def ids(self, role: str) -> dict[int, str]:
        """Frame ID -> device of every frame of ``role`` (e.g. ``"sensors"``)."""
        return {e.frame_id: e.device for e in self.by_id.values() if e.role == role}


class DbcCodec:
    """A cantools message as a :class:`Codec`."""

    def __init__(self, message: Any) -> None:
        self._message = message
        self.name: str = message.name
        self.frame_id: int = message.frame_id
        self.signal_names = tuple(sig.name for sig in message.signals)
        self.units = {s.name: s.unit or "" for s in message.signals}
        self.choices = {s.name: {int(k): str(v) for k, v in s.choices.items()}
                        for s in message.signals if s.choices}

    def decode(self, data: bytes) -> Mapping[str, float]:
        try:
            return self._message.decode(data, decode_choices=False)
        except Exception as exc:  # cantools raises several unrelated types
            raise FrameError(f"frame 0x{self.frame_id:03X} ({self.name}): {exc}",
                             self.frame_id) from exc


def _role(message_name: str) -> str:
    """The role of a DBC message from its name (``HYD_Sensors`` -> ``sensors``)."""
    suffix = message_name.rsplit("_", 1)[-1].lower()
    return suffix if suffix in ROLES else message_name.lower()


def _entries(device: str, codecs: Mapping[str, Codec]) -> list[Decoded]:
    named = [(role, c, codec_signals(c)) for role, c in codecs.items()]
    schemas = signal_schemas(device, tuple((c.name, sigs) for _, c, sigs in named))
    return [Decoded(device, role, codec_frame_id(c), c, sigs, schemas[c.name])
            for role, c, sigs in named]
