"""A user's own law for the built-in servo valve board: proportional position control.

Any class with ``reset()``, ``step(sensors, k) -> commands`` and ``monitor()``
is a controller (docs/controllers.md).  ``devices`` says which boards it is
for; ``scenario`` in ``__init__`` receives the task (its ``reference(t)``).
"""

from __future__ import annotations

from typing import Any, Mapping

DT = 1e-3  # the servo valve board's model time per tick


class PositionP:
    """u = kp (r - y), saturated to the spool's -1..1; monitor: r, e = y - r, u."""

    devices = ("hydraulic",)
    dt = DT

    def __init__(self, scenario: Any = None, kp: float = 60.0) -> None:
        self.reference = scenario.reference if scenario is not None else (lambda t: (0.055, 0.0, 0.0, 0.0))
        self.kp = kp
        self.reset()

    def reset(self) -> None:
        self._monitor: dict[str, float] = {}

    def step(self, sensors: Mapping[str, float], k: int) -> dict[str, float]:
        r = self.reference(k * DT)[0]
        y = sensors["Position"]
        u = max(-1.0, min(1.0, self.kp * (r - y)))
        self._monitor = {"r": r, "e": y - r, "u": u}
        return {"SpoolCmd": u}

    def monitor(self) -> dict[str, float]:
        return dict(self._monitor)
