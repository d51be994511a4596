"""A host stall in the SYNC cycle: the caught-up SYNCs must not step the board on one held command.

After a stall of the whole host (every process frozen for tens of ms: a VM's vCPU not running)
the SYNC producer catches up the periods it missed.  Sent at once, those SYNCs reached the board
back to back, ahead of any command, and the board stepped its model once per SYNC on the command
it held: 55 ms open loop.  In real time that took the gyroscope's RMS_x from 0.003 (lockstep) to
0.18-0.75 (tests/test_canopen_sync_run.py), with no fail-safe.  The producer now sends each
caught-up SYNC once the command of the cycle before is on the bus (or a period after it).

Here the producer's loop (``sync_loop``) runs on fake time against a bus that runs the board and
the controller (the sans-IO nodes) whenever the producer waits, as the other processes run when
it sleeps; no wall clock.
"""

from __future__ import annotations

import can
import numpy as np

from rig import registry
from rig.metrics import tracking, tracking_indices
from rig.nodes.controller import ControllerConfig, ControllerNode
from rig.nodes.device import DeviceFirmware, FirmwareConfig
from rig.realtime.clock import TickClock
from rig.realtime.loops import StopFlag
from rig.realtime.sync_producer import sync_loop
from rig.sim.lockstep import run_lockstep
from rig.states import SYNC_COB_ID

PERIOD_NS = 1_000_000
DEVICE, LAW, SCENARIO = "gyro", "rbf-bs", "sine"
SYNCS = 3000
STALL_AT, STALL_MS = 1500, 55  # the stall of the failing real-time runs: 57-61 ms


class World:
    """The bus as the producer sees it, on fake time, with the board and the controller behind it.

    The board and the controller run only while the producer waits (``sleep``, or ``recv`` with a
    timeout), as on the host, where the producer runs at the highest priority: the board takes
    its queued frames in order, then the controller answers the newest sample (its mailbox); the
    controller's commands reach the producer's queue too, as every frame reaches every node.
    """

    def __init__(self, stall_at: int = -1, stall_ms: int = 0) -> None:
        self.ns = 0
        law, scenario = registry.resolve(DEVICE, LAW, SCENARIO)
        self.fw = DeviceFirmware(registry.make_device(DEVICE, scenario, seed=0),
                                 FirmwareConfig(cycle="sync", watchdog_ticks=500, auto_start=True))
        self.node = ControllerNode(DEVICE, registry.make_controller(DEVICE, law, scenario),
                                   ControllerConfig(node_id=self.fw.node_id, cycle="sync"))
        self.sensors_id = self.fw.proto.sensors.frame_id
        self.to_device: list[can.Message] = []
        self.to_producer: list[can.Message] = []
        self.syncs = 0
        self.ticks = 0
        self.stall_at, self.stall_ns = stall_at, stall_ms * PERIOD_NS
        self.k: list[int] = []
        self.monitor: list[dict[str, float]] = []
        self.commands: list[dict[str, float]] = []

    def now(self) -> int:
        return self.ns

    def send(self, msg: can.Message) -> None:
        self.syncs += msg.arbitration_id == SYNC_COB_ID
        self.to_device.append(msg)

    def _run_nodes(self) -> None:
        out: list[can.Message] = []
        while self.ticks <= self.ns // PERIOD_NS:  # the board's 1 ms clock, caught up
            out += self.fw.tick()
            self.ticks += 1
        for msg in self.to_device:
            self.fw.on_message(msg)
            out += self.fw.drain()
        self.to_device = []
        newest = max((i for i, m in enumerate(out) if m.arbitration_id == self.sensors_id), default=-1)
        for i, msg in enumerate(out):
            k_before = self.node.k
            replies = self.node.on_message(msg, now=self.ns / 1e9,
                                           answer=msg.arbitration_id != self.sensors_id or i == newest)
            if replies and msg.arbitration_id == self.sensors_id and self.node.k != k_before:
                self.k.append(self.node.k)
                self.monitor.append(self.node.controller.monitor())
                self.commands.append(self.node.last_command or {})
            self.to_device += replies
            self.to_producer += replies

    def _wait(self, seconds: float) -> None:
        self._run_nodes()
        self.ns += max(1, int(seconds * 1e9))
        if self.syncs == self.stall_at:
            self.ns += self.stall_ns  # the host freezes: every process, the producer too
            self.stall_at = -1

    def sleep(self, seconds: float) -> None:
        self._wait(seconds)

    def recv(self, timeout: float) -> can.Message | None:
        if not self.to_producer and timeout > 0:
            self._run_nodes()
        if self.to_producer:
            return self.to_producer.pop(0)
        if timeout > 0:
            self.ns += int(timeout * 1e9)
        return None

    def indices(self) -> dict[str, float]:
        dt = registry.model_dt(DEVICE)
        rows = {key: np.array([m[key] for m in self.monitor]) for key in self.monitor[0]}
        cmds = {key: np.array([c[key] for c in self.commands]) for key in self.commands[0]}
        return tracking_indices(DEVICE, np.array(self.k) * dt, rows, cmds, skip=1.4)


def _run(world: World) -> dict:
    clock = TickClock(PERIOD_NS, now=world.now, wake_advance=False)
    return sync_loop(world, duration_s=SYNCS * PERIOD_NS / 1e9, stop=StopFlag(), clock=clock,
                     sleep=world.sleep)


def test_undisturbed_world_runs_as_lockstep() -> None:
    """The fake bus itself: with no stall every SYNC's cycle gets its command, as in lockstep."""
    world = World()
    _run(world)
    world._run_nodes()
    reference = run_lockstep(DEVICE, LAW, SCENARIO, cycle="sync", ticks=SYNCS + 1)
    err = tracking(DEVICE)[0][2]
    n = min(len(world.k), 2900)
    assert n > 2900 - 5
    # within a sensor LSB (1e-4 here): lockstep reads the plant's truth too each tick
    np.testing.assert_allclose(np.array([m[err] for m in world.monitor[:n]]), reference.monitor[err][:n],
                               rtol=0, atol=2.5e-4)
    assert world.fw.counters.deadline_misses == 0


def test_sync_catch_up_after_a_host_stall_tracks_as_the_undisturbed_run() -> None:
    calm, stalled = World(), World(STALL_AT, STALL_MS)
    _run(calm)
    report = _run(stalled)
    assert report["late_syncs"] >= STALL_MS - 1 and report["syncs_sent"] == SYNCS  # it did catch up
    ours, theirs = stalled.indices(), calm.indices()
    # each caught-up SYNC's cycle has its command: the board never steps on a held one, so the run
    # is the undisturbed one sample for sample (before the fix: RMS_x 0.14 against 0.0030)
    for key in ours:
        if key.startswith(("RMS", "IMSC")):
            assert abs(ours[key] / theirs[key] - 1) < 1e-9, (key, ours[key], theirs[key])
    assert stalled.fw.counters.deadline_misses == 0, stalled.fw.counters
