"""Helpers of the robustness tests: a ``rig run`` in a thread, waited on by what the bus shows."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from rig.errors import RigError
from rig.realtime.conductor import Rig, RigSettings
from rig.protocol import load_protocol
from rig.recording.reader import Truncation, read_messages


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
        """Until the recording holds ``n`` commands: the controller answers the device.

        The recorder flushes every 100 ms, so a partial read of the file sees them.
        """
        command = load_protocol("hydraulic").command.frame_id
        path = self.rig.s.path
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert self.thread.is_alive(), f"the run ended early: {self.outcome and self.outcome.problems}"
            try:
                seen = sum(1 for m in read_messages(path, truncation=Truncation.STOP)
                           if m.arbitration_id == command)
            except RigError:
                seen = 0  # not written yet
            if seen >= n:
                return
            time.sleep(0.3)
        raise AssertionError(f"{n} commands not recorded within {timeout:.0f} s")

    def join(self, timeout: float = 120.0):
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "the run did not end"
        return self.outcome
