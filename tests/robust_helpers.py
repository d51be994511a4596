"""Helpers of the robustness tests: a ``rig run`` in a thread, waited on by what the bus shows."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from rig.errors import RigError
from rig.realtime.conductor import Rig, RigSettings
from rig.protocol import load_protocol
from rig.realtime.loops import EPOCH_STAMP_MIN
from rig.recording.reader import Truncation, read_messages


def on_bus_clock(stamp: float, when: tuple[float, float]) -> float:
    """``when``, ``(time.time(), time.monotonic())``, on the clock of a frame stamped ``stamp``:
    python-can's epoch, or CLOCK_MONOTONIC (as rig.realtime.loops.bus_age_s tells them apart)."""
    return when[0] if stamp > EPOCH_STAMP_MIN else when[1]


def settings(tmp_path: Path, seconds: float, **extra) -> RigSettings:
    extra.setdefault("bus_flags", ())
    return RigSettings(device="hydraulic", law="bc-td", scenario="test2", duration_s=seconds, seed=0,
                       watchdog_ms=20, path=tmp_path / "run.mcap", **extra)


class RigThread:
    """``Rig(settings).run()`` on a thread; ``outcome`` once joined."""

    def __init__(self, s: RigSettings) -> None:
        self.rig = Rig(s)
        self.outcome = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        self.outcome = self.rig.run()

    def start(self) -> "RigThread":
        self.thread.start()
        return self

    def child(self, name: str):
        return next((c for c in self.rig.children if c.name == name and c.proc is not None), None)

    def wait_commands(self, n: int, timeout: float = 60.0) -> None:
        """Until the recording holds ``n`` commands: the controller answers the device."""
        self.wait_frames(load_protocol("hydraulic").command.frame_id, n, timeout=timeout)

    def wait_frames(self, frame_id: int, n: int, *, after: tuple[float, float] | None = None,
                    timeout: float = 60.0) -> None:
        """Until the recording holds ``n`` frames of ``frame_id`` (stamped later than ``after``,
        ``(time.time(), time.monotonic())``: the bus clock is either).

        The recorder flushes every 100 ms, so a partial read of the file sees them.
        """
        path = self.rig.s.path
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert self.thread.is_alive(), f"the run ended early: {self.outcome and self.outcome.problems}"
            try:
                stamps = [m.timestamp for m in read_messages(path, truncation=Truncation.STOP)
                          if m.arbitration_id == frame_id]
            except RigError:
                stamps = []  # not written yet
            if after is not None and stamps:
                t = on_bus_clock(stamps[0], after)
                stamps = [s for s in stamps if s > t]
            if len(stamps) >= n:
                return
            time.sleep(0.1)
        raise AssertionError(f"{n} frames 0x{frame_id:03X} not recorded within {timeout:.0f} s")

    def join(self, timeout: float = 120.0):
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "the run did not end"
        return self.outcome
