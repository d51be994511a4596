"""Lockstep: the device firmware and the controller node stepped in one process on
simulated time, exchanging the same encoded frames as on the bus.

Deterministic for a seed, as fast as the CPU allows: what tests, paper
reproductions and fault campaigns use.  Each simulated tick is 1 ms of
simulated wall time; the device advances its model by its ``dt``.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field, replace
from typing import Callable, Iterable

import can
import numpy as np

from rig.nodes.device import DeviceFirmware, FirmwareConfig
from rig import registry
from rig.states import TICK_S
from rig.nodes.controller import Controller, ControllerConfig, ControllerNode
from rig.faults.specs import FaultInjector
from rig.metrics import stack_rows

BOOT_TICKS = 2  # boot-up heartbeat and NMT start, then the first sensor frame



class FaultLink:
    """The bus between the two nodes in lockstep, with an injector's faults.

    Frames held back (delay) wait in a queue per direction and are delivered
    once simulated time reaches their release time.
    """

    def __init__(self, injector: FaultInjector) -> None:
        self.injector = injector
        self._queues: dict[bool, list[tuple[float, int, can.Message]]] = {True: [], False: []}
        self._seq = 0

    def __call__(self, batch: list[can.Message], t: float, to_device: bool) -> list[can.Message]:
        queue = self._queues[to_device]
        for msg in batch:
            for release, frame in self.injector.process(msg, t, stream=to_device):
                heapq.heappush(queue, (release, self._seq, frame))
                self._seq += 1
        out = []
        while queue and queue[0][0] <= t + 1e-12:
            out.append(heapq.heappop(queue)[2])
        return out


@dataclass
class RunResult:
    """One closed-loop run: per-tick series and what the nodes counted."""

    device: str
    law: str
    scenario: str
    seed: int
    dt: float
    k: np.ndarray
    monitor: dict[str, np.ndarray]
    truth: dict[str, np.ndarray]
    commands: dict[str, np.ndarray]
    firmware: DeviceFirmware
    node: ControllerNode
    frames: list[can.Message] = field(default_factory=list)

    @property
    def t(self) -> np.ndarray:
        return self.k * self.dt


def _copy_all(frames: list[can.Message]) -> list[can.Message]:
    return [can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=m.is_extended_id,
                        timestamp=m.timestamp) for m in frames]


def run_lockstep(device: str, law: str | None = None, scenario: str | None = None, *,
                 seed: int = 0, duration: float | None = None, device_options: dict | None = None,
                 firmware_config: FirmwareConfig | None = None, faults: FaultInjector | None = None,
                 keep_frames: bool = False, ticks: int | None = None,
                 on_tick: Callable[[int, DeviceFirmware, ControllerNode], Iterable[can.Message]] | None = None,
                 params: object | None = None, controller: Controller | None = None,
                 cycle: str = "device", configure: bool = False,
                 ) -> RunResult:
    """Run ``device`` under ``law`` on ``scenario`` for the scenario's duration (model time).

    ``faults`` drop, delay, corrupt... frames between the nodes and may babble;
    ``on_tick`` may inject frames of its own each tick.  ``params``: the board's true
    parameters (default: nominal); ``controller``: a law object of one's own (then
    ``law`` is only its label).  ``cycle="sync"``: the controller sends SYNC each tick
    and the board runs its cycle on it; ``configure``: the controller configures the
    board by SDO first (the board boots device-clocked and is switched), else the board
    boots in ``cycle``.
    """
    label = law
    law, scenario = registry.resolve(device, None if controller is not None else law, scenario)
    if controller is not None:
        law = label or type(controller).__qualname__
    sc = registry.scenarios(device)[scenario]
    dev = registry.make_device(device, scenario, seed=seed, options=device_options, params=params)
    fw_config = firmware_config or FirmwareConfig()
    if not configure:
        fw_config = replace(fw_config, cycle=cycle)
    fw = DeviceFirmware(dev, fw_config)
    node = ControllerNode(device, controller if controller is not None
                          else registry.make_controller(device, law, scenario),
                          ControllerConfig(node_id=fw.node_id, cycle=cycle, configure=configure,
                                           heartbeat_ms=fw_config.heartbeat_ticks,
                                           watchdog_ms=fw_config.watchdog_ticks))
    sync = cycle == "sync"
    if ticks is None:  # an SDO transfer takes a tick: the loop starts as many later
        ticks = BOOT_TICKS + node.sdo_transfers + int(round((duration if duration is not None
                                                             else sc.duration) / dev.dt))
    monitor_rows: list[dict[str, float]] = []
    truth_rows: list[dict[str, float]] = []
    cmd_rows: list[dict[str, float]] = []
    ks: list[int] = []
    frames: list[can.Message] = []
    sensors_id = fw.proto.sensors.frame_id
    link = FaultLink(faults) if faults is not None else None

    fw_take, node_take = fw.on_message, node.on_message
    truth, monitor = dev.truth, node.controller.monitor

    def to_device(batch: list[can.Message], t: float, keep: bool = True) -> None:
        if link is not None:
            batch = link(batch, t, True)
        for msg in batch:
            msg.timestamp = t
            if keep_frames and keep:
                frames.append(msg)
            fw_take(msg)

    def to_controller(batch: list[can.Message], t: float) -> list[can.Message]:
        if link is not None:
            batch = link(batch, t, False)
        replies: list[can.Message] = []
        for msg in batch:
            msg.timestamp = t
            if keep_frames:
                frames.append(msg)
            k_before = node.k
            answer = node_take(msg)
            if answer:
                replies.extend(answer)
                if msg.arbitration_id == sensors_id and node.k != k_before:
                    ks.append(node.k)
                    monitor_rows.append(monitor())
                    cmd_rows.append(node.last_command or {})
                    truth_rows.append(truth())
        return replies

    half_tick = 0.5 * TICK_S
    for tick in range(ticks):
        t = tick * TICK_S
        out = fw.tick()
        if sync:  # the master's SYNC; the board's cycle answers it at once
            to_device([node.sync()], t)
            out.extend(fw.drain())
        if on_tick is not None:
            out.extend(on_tick(tick, fw, node))
        if faults is not None:
            noise = faults.babble(t)  # a babbling node's frames reach both nodes
            to_device(list(noise), t, keep=False)  # kept once, as the controller gets it
            out.extend(_copy_all(noise))
        replies = to_controller(out, t)
        replies += node.poll(t)
        # commands travel within the same tick period: the device applies them next tick
        to_device(replies, t + half_tick)
    return RunResult(device=device, law=law, scenario=scenario, seed=seed, dt=dev.dt,
                     k=np.array(ks, dtype=float), monitor=stack_rows(monitor_rows),
                     truth=stack_rows(truth_rows), commands=stack_rows(cmd_rows), firmware=fw, node=node,
                     frames=frames)
