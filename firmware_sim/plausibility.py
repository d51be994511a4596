"""The board's plausibility checks on its own sensor samples.

A real board checks what its ADCs give it, whatever caused the fault: a sample
that jumps by more than the physical signal can move in one tick (each board
states its limits, ``Device.sensor_step_limits``), or a noisy
sensor whose value stays exactly the same for ``stuck_ticks`` samples.  The
frozen-value check needs sensor noise: a noise-free emulated sensor legitimately
repeats its quantised value while the plant is at rest, so the firmware turns
it on only for a board whose sensors have noise, and applies it only to a
signal that has moved at least once (a signal the board does not measure in
this configuration, such as the electrostatic velocity in output feedback,
is sent as a constant).
"""

from __future__ import annotations

from typing import Mapping


class SensorPlausibility:
    """Flags the first implausible sample; ``reset()`` rearms it."""

    def __init__(self, step_limits: Mapping[str, float], *, stuck_ticks: int | None = None) -> None:
        self._jump = dict(step_limits)
        self._stuck_ticks = stuck_ticks
        self._last: dict[str, float] = {}
        self._same: dict[str, int] = {}
        self._moved: set[str] = set()

    def reset(self) -> None:
        self._last.clear()
        self._same.clear()
        self._moved.clear()

    def check(self, values: Mapping[str, float]) -> str:
        """The reason the samples are implausible, or ``""``."""
        why = ""
        seen, jump, stuck = self._last, self._jump, self._stuck_ticks
        for name, v in values.items():
            last = seen.get(name)
            seen[name] = v
            if last is None:
                continue
            if stuck:  # whether a signal moved matters to the frozen-value check only
                if v != last:
                    self._moved.add(name)
                if name in self._moved:
                    same = self._same.get(name, 0) + 1 if v == last else 0
                    self._same[name] = same
                    if same == stuck:
                        why = f"{name} frozen at {v:g} for {same} samples"
            limit = jump.get(name)
            if limit and abs(v - last) > limit:
                why = f"{name} jumped by {v - last:g} in one sample"
        return why
