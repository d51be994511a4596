"""Building a device's options from a scenario's plain mapping."""

from __future__ import annotations

from dataclasses import fields
from typing import Any, Mapping

from rig.errors import ConfigError


class FromMapping:
    """Mixin for a device's options dataclass: ``from_mapping`` rejects unknown keys.

    ``DEVICE`` names the board in the error message; ``TUPLES`` lists fields that
    a scenario or TOML file may give as a list.
    """

    DEVICE = "device"
    TUPLES: tuple[str, ...] = ()

    @classmethod
    def from_mapping(cls, m: Mapping[str, Any]):
        """Build from a Scenario's ``device_options``; an unknown key raises ConfigError naming it."""
        known = {f.name for f in fields(cls)}
        for key in m:
            if key not in known:
                raise ConfigError(f"unknown {cls.DEVICE} device option {key!r}; "
                                  f"known: {', '.join(sorted(known))}")
        values = dict(m)
        for key in cls.TUPLES:
            if key in values:
                values[key] = tuple(float(v) for v in values[key])
        return cls(**values)
