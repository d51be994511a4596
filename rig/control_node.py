"""The controller as a CAN node, without I/O: a control law speaking the board's protocol.

On each sensor frame it checks E2E, decodes, steps the law and returns the
command frame; it brings the device up (NMT start, then commands with
Enable); on corrupt or repeated sensor frames it holds the last command and
counts; it watches the device's heartbeat and status.

The tick index ``k`` handed to the law is recovered from the E2E alive
counter (counting frames lost in between), so the law's model time follows the
device's clock even when frames are lost.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Protocol as TypingProtocol

import can

from rig.clock import TICK_S  # the device's sensor frame period
from rig.errors import ConfigError, FrameError
from rig.protocol import E2EReceiver, E2EStatus, is_stale, load_protocol
from rig.states import FaultCode, NmtCommand, NmtState, faults_from_bits


class Controller(TypingProtocol):
    def reset(self) -> None: ...
    def step(self, sensors: Mapping[str, float], k: int) -> dict[str, float]: ...
    def monitor(self) -> dict[str, float]: ...


@dataclass(frozen=True)
class ControllerConfig:
    node_id: int | None = None
    heartbeat_timeout_s: float = 0.35   # 3.5 heartbeat periods of 100 ms
    recover_after: int | None = None    # ResetFault after this many healthy periods in fail-safe (None: never)

    def __post_init__(self) -> None:
        if self.recover_after is not None and not 1 <= self.recover_after <= 1_000_000:
            raise ConfigError(f"recover_after must be 1..1000000 periods, got {self.recover_after}")


@dataclass
class ControllerCounters:
    sensor_ok: int = 0
    sensor_lost: int = 0
    sensor_repeated: int = 0
    sensor_crc_errors: int = 0
    sensor_stale: int = 0     # late (delayed, reordered) frames: discarded, counter re-seated
    sensor_skipped: int = 0   # taken but not answered: a newer one was queued, or older than a period
    fault_resets: int = 0     # ResetFault commands sent by the recovery policy
    heartbeats: int = 0
    bad_frames: int = 0
    commands_sent: int = 0
    holds: int = 0
    heartbeat_timeouts: int = 0
    status_e2e_errors: int = 0  # status frames with a bad CRC or counter: not believed
    emcy: list[tuple[int, float]] = field(default_factory=list)  # (fault code, value)


class ControllerNode:
    """A law behind the board's protocol."""

    def __init__(self, device: str, controller: Controller,
                 config: ControllerConfig | None = None) -> None:
        self.config = config or ControllerConfig()
        self.proto = load_protocol(device, node_id=self.config.node_id)
        self.device_name = device
        self.controller = controller
        self.counters = ControllerCounters()
        self._rx = E2EReceiver()
        self._sensors_id = self.proto.sensors.frame_id
        self._cmd_seq = 0
        self._last_good: tuple[float, bytes] | None = None  # (time, data) of the last new sensor frame
        self.k = -1
        self.last_command: dict[str, float] | None = None
        self.device_state: dict[str, float] = {}
        self.device_nmt: NmtState | None = None
        self._last_heartbeat: float | None = None
        self.device_lost = False
        self.enable = True
        self.events: list[tuple[float, str]] = []
        self._healthy = 0  # answered periods in a row while the device is fail-safe

    def start(self) -> list[can.Message]:
        """The frames that bring the device up: NMT start for its node."""
        data = self.proto.nmt.encode({"Command": int(NmtCommand.START),
                                      "NodeId": self.proto.node_id})
        return [can.Message(arbitration_id=self.proto.nmt.frame_id, data=data, is_extended_id=False)]

    def stop(self) -> list[can.Message]:
        """Disable the device (Enable = 0), then NMT stop."""
        out = [self._command(self.last_command, enable=False)] if self.last_command is not None else []
        data = self.proto.nmt.encode({"Command": int(NmtCommand.STOP), "NodeId": self.proto.node_id})
        out.append(can.Message(arbitration_id=self.proto.nmt.frame_id, data=data, is_extended_id=False))
        return out

    def on_message(self, msg: can.Message, now: float | None = None,
                   answer: bool = True) -> list[can.Message]:
        """Take one frame; return the frames to send in answer (never raises for a bad frame).

        ``now`` is the receiver's time in the base :meth:`poll` uses (default: the
        frame's timestamp, as in lockstep).  ``answer=False`` takes a sensor frame
        without answering it (a newer one is queued, or it is too old): its E2E
        counter and tick still count, the law does not step, and it is counted as
        skipped.
        """
        now = msg.timestamp if now is None else now
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return []
        fid = msg.arbitration_id
        if fid == self._sensors_id:
            return self._on_sensors(bytes(msg.data), now, answer)
        try:
            if fid == self.proto.heartbeat.frame_id:
                return self._on_heartbeat(bytes(msg.data), now)
            elif fid == self.proto.status.frame_id:
                data = bytes(msg.data)
                if self._rx.check(fid, data).valid:
                    self.device_state = self.proto.status.decode(data)
                else:  # a corrupt or repeated status must not change what we believe of the board
                    self.counters.status_e2e_errors += 1
            elif fid == self.proto.emcy.frame_id:
                v = self.proto.emcy.decode(bytes(msg.data))
                if len(self.counters.emcy) >= 100:
                    del self.counters.emcy[:50]  # bounded: the report keeps the last 50
                self.counters.emcy.append((int(v["FaultCode"]), float(v["FaultValue"])))
                if v["FaultCode"]:
                    self._event(now, f"EMCY from device: {FaultCode(int(v['FaultCode'])).name}")
        except (FrameError, ValueError):
            self.counters.bad_frames += 1
        return []

    def poll(self, now_s: float) -> None:
        """Check the device's heartbeat; call at least every 100 ms."""
        if self._last_heartbeat is not None and not self.device_lost \
                and now_s - self._last_heartbeat > self.config.heartbeat_timeout_s:
            self.device_lost = True
            self.counters.heartbeat_timeouts += 1
            self._event(now_s, "device heartbeat lost")

    def _event(self, t: float, text: str) -> None:
        self.events.append((t, text))

    def _on_heartbeat(self, data: bytes, t: float) -> list[can.Message]:
        state = NmtState(int(self.proto.heartbeat.decode(data)["NmtState"]))
        self.counters.heartbeats += 1
        if self.device_lost:
            self.device_lost = False
            self._event(t, "device heartbeat back")
        self._last_heartbeat = t
        if state != self.device_nmt:
            self.device_nmt = state
            if state in (NmtState.BOOT_UP, NmtState.PRE_OPERATIONAL):
                self.k = -1  # the device restarted: so does the law
        if state == NmtState.PRE_OPERATIONAL and self.enable:
            return self.start()  # a board that (re)booted waits for its NMT start
        return []

    @property
    def device_faults(self) -> set[FaultCode]:
        return faults_from_bits(int(self.device_state.get("FaultBits", 0)))

    def _on_sensors(self, data: bytes, now: float, answer: bool = True) -> list[can.Message]:
        try:
            result = self._rx.check(self._sensors_id, data)
        except FrameError:
            self.counters.bad_frames += 1
            return self._hold() if answer else []
        if result.status == E2EStatus.REPEATED:
            self.counters.sensor_repeated += 1
            return []  # the device's frame came twice: its command is already on its way
        if result.status not in (E2EStatus.OK, E2EStatus.INITIAL, E2EStatus.WRONG_SEQUENCE):
            self.counters.sensor_crc_errors += 1
            return self._hold() if answer else []
        try:
            sensors = self.proto.sensors.decode(data)
        except FrameError:
            self.counters.bad_frames += 1
            return self._hold() if answer else []
        if result.status == E2EStatus.WRONG_SEQUENCE and self._last_good is not None \
                and is_stale(result.lost, (now - self._last_good[0]) / TICK_S):
            self.counters.sensor_stale += 1
            self._rx.reset(self._sensors_id)  # back to the newest frame's counter
            self._rx.check(self._sensors_id, self._last_good[1])
            return []  # old data: its tick was answered (or missed) already
        self._last_good = (now, data)
        if self.k < 0 or result.status == E2EStatus.INITIAL:
            self.k = 0
            self.controller.reset()
        else:
            lost = result.lost if result.status == E2EStatus.WRONG_SEQUENCE else 0
            self.counters.sensor_lost += lost
            self.k += 1 + lost
        self.counters.sensor_ok += 1
        if not answer:
            self.counters.sensor_skipped += 1
            return []
        command = self.controller.step(sensors, self.k)
        return [self._command(command, enable=self.enable, reset_fault=self._recovery_due(now))]

    def _recovery_due(self, now: float) -> bool:
        """The recovery policy: ResetFault once the device sat fail-safe for ``recover_after`` good periods."""
        after = self.config.recover_after
        if after is None or not self.device_state.get("FailSafe"):
            self._healthy = 0
            return False
        self._healthy += 1
        if self._healthy < after:
            return False
        self._healthy = 0  # the next try only after as many good periods again
        self.counters.fault_resets += 1
        self._event(now, f"device fail-safe for {after} healthy periods: ResetFault sent")
        return True

    def _hold(self) -> list[can.Message]:
        """A bad sensor frame: repeat the last command so the device keeps its hold."""
        self.counters.holds += 1
        self._healthy = 0
        if self.last_command is None:
            return []
        return [self._command(self.last_command, enable=self.enable)]

    def _command(self, values: dict[str, float], *, enable: bool,
                 reset_fault: bool = False) -> can.Message:
        self.last_command = values  # not mutated: a hold re-sends it, the series keep it
        payload = {**values, "Enable": 1 if enable else 0, "ResetFault": 1 if reset_fault else 0}
        codec = self.proto.command
        data = codec.encode(payload, counter=self._cmd_seq)
        self._cmd_seq = (self._cmd_seq + 1) % 15
        self.counters.commands_sent += 1
        return can.Message(arbitration_id=codec.frame_id, data=data, is_extended_id=False)

    def reset_fault(self) -> list[can.Message]:
        """Ask the device to clear its latched faults (and re-enable)."""
        return [self._command(self.last_command or {}, enable=self.enable, reset_fault=True)]
