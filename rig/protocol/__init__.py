"""The devices' frame protocols: one DBC per device, compiled into fast codecs.

    proto = load_protocol("hydraulic", node_id=1)      # compiled once; cached
    data = proto.command.encode({"SpoolCmd": 0.3, "Enable": 1}, counter=k)
    values = proto.sensors.decode(data)                  # FrameError on a wrong DLC
    rx = E2EReceiver(); result = rx.check(frame_id, data)  # .status, .lost, .counter

The DBCs (``firmware_sim/<device>/<device>.dbc``) are written with the default node
IDs; another node ID moves every node-relative ID (all but NMT 0x000) at
compile time: ``new = (id & ~0x7F) | node_id`` (CANopen function code + node).
"""

from __future__ import annotations

import copy
from functools import lru_cache
from pathlib import Path
from typing import Any

import cantools

from rig import devices
from rig.errors import ConfigError, UnknownFrameError
from rig.protocol.codec import Codec
from rig.protocol.e2e import (COUNTER_MODULUS, E2EReceiver, E2EResult, E2EStatus,
                              crc8_sae_j1850, e2e_crc, is_stale, protect)

__all__ = ["Budget", "COUNTER_MODULUS", "DEFAULT_NODE_IDS", "DEVICES", "Codec", "E2EReceiver",
           "E2EResult", "E2EStatus", "Protocol", "bus_budget", "compile_protocol", "crc8_sae_j1850",
           "dbc_path", "e2e_crc", "is_stale", "load_database", "load_protocol", "protect"]

DEVICES = devices.BUILTIN_NAMES
DEFAULT_NODE_IDS = devices.default_node_ids()  # the built-in ones; any device: devices.get(name).node_id
_ROLES = {"sensors": "Sensors", "command": "Command", "status": "Status",
          "heartbeat": "Heartbeat", "emcy": "EMCY"}


def dbc_path(device: str) -> Path:
    """The DBC file of ``device`` (written with its default node ID)."""
    return devices.get(device).dbc


def _parsed(device: str) -> Any:
    return _parsed_file(str(dbc_path(device)))


@lru_cache(maxsize=None)
def _parsed_file(path: str) -> Any:
    return cantools.database.load_file(path)


def _node_relative(frame_id: int, default_node: int) -> bool:
    return frame_id != 0 and (frame_id & 0x7F) == default_node


def load_database(device: str, node_id: int | None = None) -> Any:
    """A fresh cantools ``Database`` of ``device`` with its IDs moved to ``node_id``."""
    dbc_path(device)  # validates the name
    default = devices.get(device).node_id
    node = default if node_id is None else node_id
    if not isinstance(node, int) or not 1 <= node <= 127:
        raise ConfigError(f"node ID {node_id!r} for {device}: must be 1..127")
    db = copy.deepcopy(_parsed(device))
    if node != default:
        for message in db.messages:
            if _node_relative(message.frame_id, default):
                message.frame_id = (message.frame_id & ~0x7F) | node
        db.refresh()
    return db


class Protocol:
    """One device's compiled protocol at one node ID.

    Attributes:
        device, node_id: what it was compiled for.
        database: the cantools ``Database`` (IDs moved to ``node_id``), for tools.
        sensors, command, status, heartbeat, emcy, nmt: the codecs by role.
        codecs: every codec, in DBC order.
    """

    def __init__(self, device: str, node_id: int | None = None, *, strict: bool = False) -> None:
        self.device = device
        self.database = load_database(device, node_id)
        self.node_id = devices.get(device).node_id if node_id is None else node_id
        self.strict = strict
        self.codecs = tuple(Codec(m, m.frame_id, strict=strict) for m in self.database.messages)
        self._by_id = {c.frame_id: c for c in self.codecs}
        self._by_name = {c.name: c for c in self.codecs}
        if len(self._by_id) != len(self.codecs):
            raise ConfigError(f"{dbc_path(device)}: two messages share a frame ID")
        roles = {}
        for codec in self.codecs:
            role = "nmt" if codec.name == "NMT" else next(
                (r for r, suffix in _ROLES.items() if codec.name.endswith("_" + suffix)), None)
            if role is not None:
                roles[role] = codec
        missing = (set(_ROLES) | {"nmt"}) - set(roles)
        if missing:
            raise ConfigError(f"{dbc_path(device)} lacks the {', '.join(sorted(missing))} frame(s)")
        self.sensors: Codec = roles["sensors"]
        self.command: Codec = roles["command"]
        self.status: Codec = roles["status"]
        self.heartbeat: Codec = roles["heartbeat"]
        self.emcy: Codec = roles["emcy"]
        self.nmt: Codec = roles["nmt"]

    def __repr__(self) -> str:
        return f"Protocol({self.device!r}, node_id={self.node_id})"

    @property
    def cyclic(self) -> tuple[Codec, ...]:
        """The E2E-protected frames (sensors, command, status)."""
        return tuple(c for c in self.codecs if c.e2e)

    def by_id(self, frame_id: int) -> Codec:
        """The codec of ``frame_id``; :class:`UnknownFrameError` if there is none."""
        try:
            return self._by_id[frame_id]
        except KeyError:
            raise UnknownFrameError(f"frame ID 0x{frame_id:03X} is not in the {self.device} "
                                    f"protocol (node {self.node_id})", frame_id) from None

    def by_name(self, name: str) -> Codec:
        """The codec of the DBC message ``name``."""
        try:
            return self._by_name[name]
        except KeyError:
            raise ConfigError(f"no message {name!r} in the {self.device} protocol") from None

    def decode(self, frame_id: int, data: bytes) -> dict[str, float]:
        """Decode any frame of this protocol (UnknownFrameError / FrameError)."""
        return self.by_id(frame_id).decode(data)


def compile_protocol(device: str, node_id: int | None = None, *,
                     strict: bool = False) -> Protocol:
    """A new, uncached :class:`Protocol` (own saturation counters)."""
    return Protocol(device, node_id, strict=strict)


def load_protocol(device: str, node_id: int | None = None, *, strict: bool = False) -> Protocol:
    """The compiled protocol of ``device`` at ``node_id`` (default: the DBC's), cached.

    The cached object is shared by every caller with the same arguments, and so
    are its codecs' saturation counters; use :func:`compile_protocol` for a
    private one.
    """
    dbc_path(device)  # validates the name
    return _cached(device, devices.get(device).node_id if node_id is None else node_id, strict)


@lru_cache(maxsize=None)
def _cached(device: str, node_id: int, strict: bool) -> Protocol:
    return Protocol(device, node_id, strict=strict)


def __getattr__(name: str) -> Any:
    # rig.protocol.budget imports this package: load it on first use, not here
    if name in ("Budget", "bus_budget"):
        from rig.protocol import budget
        return getattr(budget, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
