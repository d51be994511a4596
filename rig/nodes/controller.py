"""The controller as a CAN node, without I/O: a control law speaking the board's protocol.

On each sensor frame it checks E2E, decodes, steps the law and returns the
command frame; it brings the device up (NMT start, then commands with
Enable); on corrupt or repeated sensor frames it holds the last command and
counts; it watches the device's heartbeat and status.

The tick index ``k`` handed to the law is recovered from the E2E alive
counter (counting frames lost in between), so the law's model time follows the
device's clock even when frames are lost.

As a CANopen master (``configure``) it first sets the board up by SDO, from the
board's EDS: producer heartbeat time (0x1017), watchdog (0x2000) and TPDO1
transmission type (0x1800 sub 2: 1 for the SYNC cycle, 0xFE for the device's
clock), each written, read back and checked, and only then sends the NMT
start.  In the SYNC cycle it is the SYNC producer: :meth:`ControllerNode.sync`
gives the frame its caller sends every 1 ms.  It consumes the heartbeat with a
timeout of the producer time times :data:`HEARTBEAT_FACTOR`.

The SDO client is a small expedited one of its own: python-canopen's client
blocks on a network thread for each reply, and this node is sans-IO (lockstep
steps it on simulated time).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol as TypingProtocol

import can

from rig.states import SYNC_COB_ID, TICK_S  # TICK_S: the device's sensor frame period
from rig.errors import ConfigError, FrameError
from rig.protocol import E2EReceiver, E2EStatus, is_stale, load_protocol
from rig.states import FaultCode, NmtCommand, NmtState, faults_from_bits


class Controller(TypingProtocol):
    def reset(self) -> None: ...
    def step(self, sensors: Mapping[str, float], k: int) -> dict[str, float]: ...
    def monitor(self) -> dict[str, float]: ...


HEARTBEAT_FACTOR = 3.5   # heartbeat timeout = producer time x this (3 periods lost, half one late)
SDO_TIMEOUT_S = 0.5      # per request; a board answers within a tick or two
SDO_TRIES = 4
CYCLES = ("device", "sync")
TPDO_TYPE = {"device": 0xFE, "sync": 1}  # TPDO1 transmission type of each cycle
# looked up once: an enum member's class attribute costs more than the test it is in
_REPEATED, _INITIAL, _WRONG_SEQUENCE = E2EStatus.REPEATED, E2EStatus.INITIAL, E2EStatus.WRONG_SEQUENCE
_ACCEPTED = (E2EStatus.OK, _INITIAL, _WRONG_SEQUENCE)


@dataclass(frozen=True)
class ControllerConfig:
    node_id: int | None = None
    heartbeat_timeout_s: float | None = None  # None: the producer time x HEARTBEAT_FACTOR
    recover_after: int | None = None    # ResetFault after this many healthy periods in fail-safe (None: never)
    cycle: str = "device"               # "sync": this node sends SYNC every 1 ms (the caller's clock)
    configure: bool = False             # act as the master: configure the board by SDO, then start it
    heartbeat_ms: int | None = None     # 0x1017 to write (None: the EDS's default)
    watchdog_ms: int | None = None      # 0x2000 to write (None: the EDS's default)

    def __post_init__(self) -> None:
        if self.recover_after is not None and not 1 <= self.recover_after <= 1_000_000:
            raise ConfigError(f"recover_after must be 1..1000000 periods, got {self.recover_after}")
        if self.cycle not in CYCLES:
            raise ConfigError(f"cycle must be one of {', '.join(CYCLES)}, got {self.cycle!r}")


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
    syncs_sent: int = 0
    sdo_requests: int = 0
    sdo_timeouts: int = 0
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
        self._decode_sensors = self.proto.sensors.decode
        self._cmd_seq = 0
        self._last_good: tuple[float, bytes] | None = None  # (bus time, data) of the last new sensor frame
        self.k = -1
        self.last_command: dict[str, float] | None = None
        self.device_state: dict[str, float] = {}
        self.device_nmt: NmtState | None = None
        self._last_heartbeat: float | None = None
        self.device_lost = False
        self.enable = True
        self.events: list[tuple[float, str]] = []
        self._healthy = 0  # answered periods in a row while the device is fail-safe
        self._sdo_rx = 0x580 + self.proto.node_id
        self._sdo_tx = 0x600 + self.proto.node_id
        from rig.nodes import od as board_od  # the EDS: what a master knows of the board
        od = board_od.load_od(device, self.proto.node_id)
        producer_ms = self.config.heartbeat_ms if self.config.configure and \
            self.config.heartbeat_ms is not None else int(od[0x1017].default)
        self.heartbeat_timeout_s = self.config.heartbeat_timeout_s if self.config.heartbeat_timeout_s \
            is not None else (producer_ms * HEARTBEAT_FACTOR / 1000 if producer_ms else None)
        self._steps: list[tuple[Any, int]] = []  # (OD variable, value) the master writes
        if self.config.configure:
            wanted = ((od[0x1017], self.config.heartbeat_ms), (od[board_od.WATCHDOG_TIME],
                      self.config.watchdog_ms), (od[board_od.SYNC_TPDO][2], TPDO_TYPE[self.config.cycle]))
            self._steps = [(var, int(var.default) if value is None else int(value)) for var, value in wanted]
        self.configured = not self.config.configure
        self.config_error = ""
        self.readback: dict[str, int] = {}  # "0x1017" / "0x1800.2" -> the value read back
        self._sdo_step: int | None = None   # 2 x step (+1 while reading back); None: idle
        self._sdo_sent: float | None = None
        self._sdo_tries = 0

    def start(self) -> list[can.Message]:
        """The frames that bring the device up: the SDO configuration (master), else NMT start."""
        if not self.configured:
            return self._begin_configuration()
        data = self.proto.nmt.encode({"Command": int(NmtCommand.START),
                                      "NodeId": self.proto.node_id})
        return [can.Message(arbitration_id=self.proto.nmt.frame_id, data=data, is_extended_id=False)]

    def sync(self) -> can.Message:
        """A SYNC frame to send now (the SYNC cycle's 1 ms; 0 bytes: no 0x1019 counter)."""
        self.counters.syncs_sent += 1
        return can.Message(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=False)

    @property
    def sdo_transfers(self) -> int:
        """SDO transfers of the configuration (a write and a read back per object)."""
        return 2 * len(self._steps)

    # -- the master's SDO configuration -----------------------------------------
    def _begin_configuration(self) -> list[can.Message]:
        if self.config_error or self._sdo_step is not None:
            return []  # failed for good, or under way
        self._sdo_step = 0
        return self._sdo_request()

    def _sdo_request(self) -> list[can.Message]:
        assert self._sdo_step is not None
        var, value = self._steps[self._sdo_step // 2]
        if self._sdo_step % 2 == 0:  # expedited download, size indicated
            raw = var.encode_raw(value)
            head = bytes([0x23 | ((4 - len(raw)) << 2)]) + struct.pack("<HB", var.index, var.subindex)
            data = head + raw.ljust(4, b"\0")
        else:
            data = bytes([0x40]) + struct.pack("<HB", var.index, var.subindex) + bytes(4)
        self._sdo_sent = None  # stamped by the next poll (this node is told the time there)
        self.counters.sdo_requests += 1
        return [can.Message(arbitration_id=self._sdo_tx, data=data, is_extended_id=False)]

    @staticmethod
    def _where(var: Any) -> str:
        return f"0x{var.index:04X}" + (f".{var.subindex}" if var.subindex else "")

    def _config_failed(self, now: float, text: str) -> list[can.Message]:
        self.config_error = f"SDO configuration of node {self.proto.node_id} failed: {text}"
        self._sdo_step = None
        self._event(now, self.config_error)
        return []

    def _on_sdo_response(self, data: bytes, now: float) -> list[can.Message]:
        if self._sdo_step is None or len(data) != 8:
            return []
        var, value = self._steps[self._sdo_step // 2]
        cmd, index, sub = data[0], *struct.unpack_from("<HB", data, 1)
        if (index, sub) != (var.index, var.subindex):
            return []  # not the answer to this request
        writing = self._sdo_step % 2 == 0
        if cmd == 0x80:
            code = struct.unpack_from("<L", data, 4)[0]
            verb = "write" if writing else "read"
            return self._config_failed(now, f"{verb} of {self._where(var)} aborted 0x{code:08X}")
        if (cmd != 0x60) if writing else (cmd & 0xE0 != 0x40):
            # the reply to an earlier request: a retry's twin, or one sent as the board booted
            # (its boot-up started the configuration over while the reply was on its way)
            return []
        if not writing:
            if cmd & 0xE3 != 0x43:  # expedited upload, size indicated
                return self._config_failed(now, f"read of {self._where(var)}: reply 0x{cmd:02X}")
            got = var.decode_raw(data[4:8 - ((cmd >> 2) & 3)])
            self.readback[self._where(var)] = int(got)
            if got != value:
                return self._config_failed(now, f"{self._where(var)} reads back {got}, {value} written")
        self._sdo_step += 1
        self._sdo_tries = 0
        if self._sdo_step < 2 * len(self._steps):
            return self._sdo_request()
        self._sdo_step = None
        self.configured = True
        self._event(now, "board configured by SDO (read back): "
                    + ", ".join(f"{k}={v}" for k, v in self.readback.items()))
        return self.start()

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
        frame's timestamp, as in lockstep).  Whether a sensor frame after a counter jump is a late
        one is told by the frames' own timestamps (``now`` for a frame without one): the time
        between them on the bus, as lockstep and a replay of the recording see it, not when a
        receiver that fell behind took them.  ``answer=False`` takes a sensor frame
        without answering it (a newer one is queued, or it is too old): its E2E
        counter and tick still count, the law does not step, and it is counted as
        skipped.
        """
        now = msg.timestamp if now is None else now
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return []
        fid = msg.arbitration_id
        if fid == self._sensors_id:
            return self._on_sensors(bytes(msg.data), now, msg.timestamp or now, answer)
        if fid == self._sdo_rx:
            return self._on_sdo_response(bytes(msg.data), now)
        if fid == SYNC_COB_ID:
            return []  # another master's SYNC (not the board's EMCY, 0x080 + node)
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

    def poll(self, now_s: float) -> list[can.Message]:
        """Check the device's heartbeat and the SDO reply due; call at least every 100 ms.

        Returns the frames to send now (an SDO request repeated after a timeout).
        """
        if self._last_heartbeat is not None and not self.device_lost \
                and self.heartbeat_timeout_s is not None \
                and now_s - self._last_heartbeat > self.heartbeat_timeout_s:
            self.device_lost = True
            self.counters.heartbeat_timeouts += 1
            self._event(now_s, "device heartbeat lost")
        if self._sdo_step is None:
            return []
        if self._sdo_sent is None:
            self._sdo_sent = now_s
        if now_s - self._sdo_sent <= SDO_TIMEOUT_S:
            return []
        self.counters.sdo_timeouts += 1
        self._sdo_tries += 1
        if self._sdo_tries < SDO_TRIES:
            return self._sdo_request()
        var = self._steps[self._sdo_step // 2][0]
        if self.device_nmt is None:  # never heard: not up yet; its boot-up heartbeat starts it over
            self._sdo_step, self._sdo_tries = None, 0
            return []
        return self._config_failed(now_s, f"no SDO reply for {self._where(var)} in "
                                          f"{SDO_TRIES} x {SDO_TIMEOUT_S:g} s")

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
        if state == NmtState.BOOT_UP and self.config.configure:
            self.configured = False  # a reset restores the power-on values: configure again
            self._sdo_step, self._sdo_tries = None, 0
        if state == NmtState.PRE_OPERATIONAL and self.enable:
            return self.start()  # a board that (re)booted waits for its NMT start
        return []

    @property
    def device_faults(self) -> set[FaultCode]:
        return faults_from_bits(int(self.device_state.get("FaultBits", 0)))

    def _on_sensors(self, data: bytes, now: float, stamp: float,
                    answer: bool = True) -> list[can.Message]:
        try:
            result = self._rx.check(self._sensors_id, data)
        except FrameError:
            self.counters.bad_frames += 1
            return self._hold() if answer else []
        status = result.status
        if status is _REPEATED:
            self.counters.sensor_repeated += 1
            return []  # the device's frame came twice: its command is already on its way
        if status not in _ACCEPTED:
            self.counters.sensor_crc_errors += 1
            return self._hold() if answer else []
        try:
            sensors = self._decode_sensors(data)
        except FrameError:
            self.counters.bad_frames += 1
            return self._hold() if answer else []
        if status is _WRONG_SEQUENCE and self._last_good is not None \
                and is_stale(result.lost, (stamp - self._last_good[0]) / TICK_S):
            self.counters.sensor_stale += 1
            self._rx.reset(self._sensors_id)  # back to the newest frame's counter
            self._rx.check(self._sensors_id, self._last_good[1])
            return []  # old data: its tick was answered (or missed) already
        self._last_good = (stamp, data)
        if self.k < 0 or status is _INITIAL:
            self.k = 0
            self.controller.reset()
        elif status is _WRONG_SEQUENCE:
            self.counters.sensor_lost += result.lost
            self.k += 1 + result.lost
        else:
            self.k += 1
        self.counters.sensor_ok += 1
        if not answer:
            self.counters.sensor_skipped += 1
            return []
        command = self.controller.step(sensors, self.k)
        # without a recovery policy the healthy-period count is never read: no call per period
        reset = self.config.recover_after is not None and self._recovery_due(now)
        return [self._command(command, enable=self.enable, reset_fault=reset)]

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
