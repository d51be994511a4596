"""A scenario: one of a paper's tasks, as the rig runs it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

from controllers.references import Reference


@dataclass(frozen=True)
class Scenario:
    """A reference to track, how long, and what the device does meanwhile.

    ``device_options`` are plain values handed to the device emulator (noise,
    disturbance, parameter spread); ``law_options`` to the control law.  Both
    are data, so the controller and the device stay independent packages.
    """

    name: str
    reference: Reference | tuple[Reference, ...]
    duration: float  # model-time units (seconds for the servo valve board)
    description: str = ""
    device_options: Mapping[str, Any] = field(default_factory=dict)
    law_options: Mapping[str, Any] = field(default_factory=dict)
    skip: float = 0.0  # model time excluded from the indices (start-up transient)
