"""Building a device's options from a scenario's plain mapping."""

from __future__ import annotations

from dataclasses import fields
from typing import Any, Mapping

from rig.errors import ConfigError



def check_keys(cls: type, m: Mapping[str, Any], device: str) -> dict[str, Any]:
    """``m`` as a dict, or ConfigError naming the first key ``cls`` has no field for."""
    known = {f.name for f in fields(cls)}
    for key in m:
        if key not in known:
            raise ConfigError(f"unknown {device} device option {key!r}; known: {', '.join(sorted(known))}")
    return dict(m)
