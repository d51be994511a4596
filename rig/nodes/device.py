"""The device firmware as a CAN node, without I/O (sans-IO).

What every board of the rig does, whatever its plant: CANopen-like NMT states
with a heartbeat, enable/disable by the command frame, zero-order hold of the
latest valid command, a command watchdog with a latched fail-safe state,
E2E checks on the command, EMCY frames on every fault, a status frame; an
SDO server on its object dictionary (the EDS, :mod:`rig.nodes.od`).
Two cycles: device-clocked (TPDO1 transmission type 0xFE: the board samples
and sends on its own 1 ms clock) or SYNC-driven (type 1..240: the board
samples on the SYNC, 0x080, and applies the command received in the cycle at
the next SYNC); the 1 ms clock keeps the heartbeat, the status and the
watchdog, which also trips on missing SYNCs.
CiA 301: PDOs (sensors, status) only in OPERATIONAL; SDO in PRE-OPERATIONAL
and OPERATIONAL; EMCY on a change of the error state (docs/canopen.md).

The node never touches a bus or a clock: :meth:`DeviceFirmware.on_message`
takes received frames and :meth:`DeviceFirmware.tick` returns the frames of
one 1 ms tick; in the SYNC cycle :meth:`DeviceFirmware.drain` takes the
frames a SYNC made (its TPDO), to send at once.  The real-time runner calls
them from the clock; the lockstep runner from simulated time; both exchange
the same encoded frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol as TypingProtocol, Mapping

import can

from rig.protocol import E2EReceiver, E2EStatus, is_stale, load_protocol
from rig.nodes import od as board_od
from firmware_sim.plausibility import SensorPlausibility
from rig.nodes.sdo import SdoServer
from rig.states import (EMCY_ERROR_CODE, FAIL_SAFE_FAULTS, SYNC_COB_ID, FaultCode, NmtCommand, NmtState,
                        fault_bits)
from rig.errors import ConfigError, FrameError


class Device(TypingProtocol):
    """The board without its bus (``firmware_sim/<device>/board.py``)."""

    name: str
    dt: float

    def reset(self) -> None: ...
    def apply(self, command: Mapping[str, float]) -> None: ...
    def fail_safe(self) -> None: ...
    def step(self) -> None: ...
    def sense(self) -> dict[str, float]: ...
    def limit_faults(self) -> set[int]: ...


CYCLES = ("device", "sync")
# looked up once: an enum member's class attribute costs more than the test it is in
_OPERATIONAL = NmtState.OPERATIONAL
_ACCEPTED = (E2EStatus.OK, E2EStatus.INITIAL, E2EStatus.WRONG_SEQUENCE)
_WRONG_SEQUENCE = E2EStatus.WRONG_SEQUENCE


@dataclass(frozen=True)
class FirmwareConfig:
    """Settings of the board's firmware; times in ticks of 1 ms."""

    node_id: int | None = None      # None: the DBC's default node
    watchdog_ticks: int = 20        # no valid command for this long -> fail-safe (0x2000)
    heartbeat_ticks: int = 100      # 10 Hz (0x1017 at boot)
    status_ticks: int = 100         # 10 Hz
    e2e_error_limit: int = 5        # consecutive invalid commands before an E2E EMCY
    auto_start: bool = False        # go operational at boot, without an NMT start
    sensor_stuck_ticks: int | None = None  # frozen this long: implausible (None: 50 with noisy sensors)
    cycle: str = "device"           # at boot: "device" (own 1 ms clock) or "sync" (0x1800 sub 2)

    def __post_init__(self) -> None:
        if self.cycle not in CYCLES:
            raise ConfigError(f"cycle must be one of {', '.join(CYCLES)}, got {self.cycle!r}")
        for name in ("watchdog_ticks", "heartbeat_ticks", "status_ticks", "e2e_error_limit"):
            if getattr(self, name) < 1:
                raise ConfigError(f"firmware setting {name} must be >= 1, got {getattr(self, name)}")


@dataclass
class FirmwareCounters:
    """What the firmware counted; reported in the status frame and at the end."""

    ticks: int = 0
    commands_ok: int = 0
    deadline_misses: int = 0
    watchdog_trips: int = 0
    e2e_errors: int = 0
    e2e_lost: int = 0
    e2e_stale: int = 0        # late (delayed, reordered) commands: discarded
    bad_frames: int = 0       # unknown to this node's protocol, wrong DLC, undecodable
    range_errors: int = 0
    emcy_sent: int = 0
    syncs: int = 0            # SYNC frames taken (after boot-up)


class DeviceFirmware:
    """One board's firmware: the plant, its sensors and its protocol."""

    def __init__(self, device: Device, config: FirmwareConfig | None = None) -> None:
        self.device = device
        self.config = config or FirmwareConfig()
        self.proto = load_protocol(device.name, node_id=self.config.node_id)
        self.node_id = self.proto.node_id
        self._cmd = self.proto.command
        self._nmt_id, self._cmd_id = self.proto.nmt.frame_id, self._cmd.frame_id
        # checked after decoding: only the signals whose bits can carry a value out of range
        self._cmd_ranges = tuple((name, lo, hi) for name, (lo, hi) in self._cmd.ranges.items()
                                 if name in self._cmd.can_exceed)
        self._rx = E2EReceiver()
        stuck = self.config.sensor_stuck_ticks
        if stuck is None:
            noisy = bool(getattr(getattr(device, "options", None), "noise", False))
            stuck = 50 if noisy else None
        self.sensor_stuck_ticks = stuck
        self._status_ticks = self.config.status_ticks
        self._sdo_rx = 0x600 + self.node_id
        self._sdo_tx = 0x580 + self.node_id
        self._sdo = SdoServer(board_od.load_od(device.name, self.node_id), board_od.BoardObjects(self))
        self._plausibility = SensorPlausibility(getattr(device, "sensor_step_limits", {}),
                                                stuck_ticks=stuck)
        self.counters = FirmwareCounters()
        self.events: list[tuple[int, str]] = []  # (tick, text): state changes, for the log
        self._reset_node()

    # -- state ---------------------------------------------------------------
    def _reset_node(self) -> None:
        self.device.reset()
        self.device.fail_safe()
        self.nmt = NmtState.BOOT_UP
        self.enabled = False
        self.fail_safe = False
        self.faults: set[int] = set()
        self._latched: set[int] = set()
        self._last_valid_tick: int | None = None
        self._fresh_command: Mapping[str, float] | None = None
        self._awaiting_command = False
        self._consecutive_invalid = 0
        self._last_cmd: tuple[int, bytes] | None = None  # (tick, data) of the last new command
        self._seq = {"sensors": 0, "status": 0}
        self._pending: list[can.Message] = []
        self._booted = False
        # the object dictionary's settings, at their power-on values
        self.watchdog_ticks = self.config.watchdog_ticks
        self.e2e_error_limit = self.config.e2e_error_limit
        self.heartbeat_ms = self.config.heartbeat_ticks
        self._heartbeat_due = 0
        self.tpdo_type = 1 if self.config.cycle == "sync" else board_od.DEVICE_CLOCKED  # 0x1800 sub 2
        self._sync_mode = self.tpdo_type in board_od.SYNC_TYPES
        self._syncs_in_cycle = 0          # SYNCs since the last TPDO (type n: every n-th)
        self._last_sync_tick: int | None = None
        self.error_history: list[int] = []   # 0x1003, newest first
        self._last_data: dict[int, bytes] = {}  # frame ID -> data of the last PDO sent

    def _event(self, text: str) -> None:
        self.events.append((self.counters.ticks, text))

    def _set_nmt(self, state: NmtState) -> None:
        if state != self.nmt:
            self._event(f"NMT {self.nmt.name} -> {state.name}")
            self.nmt = state
            if state != NmtState.OPERATIONAL:
                self._disable("NMT state")

    def _disable(self, why: str) -> None:
        if self.enabled:
            self._event(f"disabled ({why})")
        self.enabled = False
        self._awaiting_command = False
        self.device.fail_safe()

    def _trip(self, fault: FaultCode, value: float = 0.0) -> None:
        """Raise a fault: EMCY once per onset; fail-safe for the latched kinds."""
        if fault in self.faults:
            return
        self.faults.add(fault)
        self._emcy(fault, value)
        if fault in FAIL_SAFE_FAULTS:
            self._latched.add(fault)
            if not self.fail_safe:
                self._event(f"fail-safe: {fault.name}")
            self.fail_safe = True
            if fault == FaultCode.WATCHDOG:
                self.counters.watchdog_trips += 1
            self._disable(fault.name)

    def _clear_faults(self) -> None:
        """ResetFault: clear what is no longer active; contact stays while it lasts.

        The error-reset EMCY goes out only when this clears the last fault: a
        controller holding ResetFault with nothing active gets none (CiA 301:
        EMCY on a change of the error state).
        """
        still = {f for f in self.device.limit_faults()}
        had_faults = bool(self.faults)
        if self.faults - still:
            self._event(f"faults reset: {sorted(FaultCode(f).name for f in self.faults - still)}")
        self.faults &= still
        self._latched &= still
        self._plausibility.reset()
        self.fail_safe = bool(self._latched)
        if had_faults and not self.faults:
            self._emcy(FaultCode.NONE, 0.0)

    # -- frames in -----------------------------------------------------------
    def on_message(self, msg: can.Message) -> None:
        """Take one received frame; never raises for a bad frame (counted instead)."""
        if msg.is_error_frame or msg.is_remote_frame:
            return
        fid = msg.arbitration_id
        if fid == self._cmd_id and not msg.is_extended_id:
            self._on_command(bytes(msg.data))
        elif fid == self._nmt_id and not msg.is_extended_id:
            self._on_nmt(bytes(msg.data))
        elif self.is_sdo_request(msg):
            self._on_sdo(bytes(msg.data))
        elif fid == SYNC_COB_ID and not msg.is_extended_id:
            self._on_sync(len(msg.data))
        # every other frame belongs to another node: a real board ignores it

    def is_sdo_request(self, msg: can.Message) -> bool:
        """Whether ``msg`` is a request to this board's SDO server (0x600 + node ID)."""
        return msg.arbitration_id == self._sdo_rx and not msg.is_extended_id

    def _on_sdo(self, data: bytes) -> None:
        if self.nmt not in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL):
            return  # CiA 301: no SDO in STOPPED (nor before boot-up)
        reply = self._sdo.on_request(data)
        if reply is not None:  # sent with the next tick's frames
            self._pending.append(can.Message(arbitration_id=self._sdo_tx, data=reply,
                                             is_extended_id=False))

    @property
    def sync_mode(self) -> bool:
        """Whether the cycle runs on the SYNC (TPDO1 transmission type 1..240)."""
        return self._sync_mode

    def set_tpdo_type(self, value: int) -> None:
        """0x1800 sub 2: 1..240 the SYNC cycle (TPDO on every n-th SYNC), 0xFE/0xFF the own clock."""
        was = self.sync_mode
        self.tpdo_type = value
        self._sync_mode = value in board_od.SYNC_TYPES
        self._syncs_in_cycle = 0
        if self.sync_mode != was:
            self._last_sync_tick = self.counters.ticks  # the first SYNC gets a whole watchdog time
            self._event(f"cycle: {'SYNC' if self.sync_mode else 'device clock'} "
                        f"(TPDO1 transmission type 0x{value:02X})")

    def _on_sync(self, dlc: int) -> None:
        """A SYNC: in the SYNC cycle, apply the cycle's command, step, sample, send the TPDO."""
        if not self._booted:
            return  # not powered up yet
        if dlc > 1:  # 0 bytes, or 1 with a counter (0x1019, not kept here)
            self.counters.bad_frames += 1
            return
        self.counters.syncs += 1
        self._last_sync_tick = self.counters.ticks
        if not self._sync_mode:
            return  # a device-clocked board takes no notice of SYNC
        self._syncs_in_cycle += 1
        send = self._syncs_in_cycle >= self.tpdo_type
        if send:
            self._syncs_in_cycle = 0
        self._cycle(self.counters.ticks, self._pending, send, False)

    def drain(self) -> list[can.Message]:
        """The frames made since the last tick (a SYNC's TPDO, SDO replies), to send now."""
        out, self._pending = self._pending, []
        return out

    def _on_nmt(self, data: bytes) -> None:
        try:
            values = self.proto.nmt.decode(data)
        except FrameError:
            self.counters.bad_frames += 1
            return
        target = int(values["NodeId"])
        if target not in (0, self.node_id):
            return
        cs = int(values["Command"])
        if cs == NmtCommand.START:
            self._set_nmt(NmtState.OPERATIONAL)
        elif cs == NmtCommand.STOP:
            self._set_nmt(NmtState.STOPPED)
        elif cs == NmtCommand.ENTER_PRE_OPERATIONAL:
            self._set_nmt(NmtState.PRE_OPERATIONAL)
        elif cs in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
            self._event("NMT reset")
            counters = self.counters
            self._reset_node()
            self._sdo.reset()
            self.counters = counters
        else:
            self.counters.bad_frames += 1

    def _on_command(self, data: bytes) -> None:
        try:
            result = self._rx.check(self._cmd_id, data)
        except FrameError:
            self.counters.bad_frames += 1
            self._invalid_command()
            return
        status = result.status
        if status not in _ACCEPTED:
            self.counters.e2e_errors += 1
            self._invalid_command()
            return
        if status is _WRONG_SEQUENCE and self._last_cmd is not None \
                and is_stale(result.lost, self.counters.ticks - self._last_cmd[0]):
            self.counters.e2e_stale += 1
            self._rx.reset(self._cmd.frame_id)  # back to the newest command's counter
            self._rx.check(self._cmd.frame_id, self._last_cmd[1])
            return
        self._last_cmd = (self.counters.ticks, data)
        if status is _WRONG_SEQUENCE:
            self.counters.e2e_lost += result.lost
        try:
            values = self._cmd.decode(data)
        except FrameError:
            self.counters.bad_frames += 1
            self._invalid_command()
            return
        self._consecutive_invalid = 0
        if self.nmt != _OPERATIONAL:
            return
        if values.get("ResetFault"):
            self._clear_faults()
        if not values.get("Enable"):
            self._disable("command")
            self._last_valid_tick = self.counters.ticks
            return
        if self.fail_safe:
            return  # latched: only ResetFault (with the fault gone) re-enables
        if not self.enabled:
            self.enabled = True
            self._event("enabled")
        self._fresh_command = values
        self._last_valid_tick = self.counters.ticks
        self.counters.commands_ok += 1

    @property
    def awaiting_command(self) -> bool:
        """A sample went out while enabled and no valid command has answered it yet: a tick
        now would hold the last command (a deadline miss)."""
        return self._awaiting_command and self._fresh_command is None

    def _invalid_command(self) -> None:
        self._consecutive_invalid += 1
        if self._consecutive_invalid == self.e2e_error_limit:
            self._trip(FaultCode.E2E, float(self._consecutive_invalid))

    # -- one tick ------------------------------------------------------------
    def tick(self, catch_up: bool = False) -> list[can.Message]:
        """Run one 1 ms tick; return the frames to transmit, in order.

        ``catch_up``: the tick runs a period or more behind its deadline (the board's own
        process was held up).  In the SYNC cycle such a tick does not age the watchdog: the
        SYNCs and commands sent meanwhile by nodes held up alike are not taken yet, and a
        burst of catch-up ticks would trip it before they come.
        """
        out = self._pending
        self._pending = []
        k = self.counters.ticks
        if not self._booted:
            self._booted = True
            out.append(self._heartbeat(NmtState.BOOT_UP))
            self._set_nmt(NmtState.OPERATIONAL if self.config.auto_start
                          else NmtState.PRE_OPERATIONAL)
        if self.faults and FaultCode.E2E in self.faults and self._consecutive_invalid == 0:
            self.faults.discard(FaultCode.E2E)  # valid commands again: the E2E fault clears
        if not self._sync_mode:
            self._cycle(k, out, True, True)
        elif self.enabled:
            if catch_up:
                self._hold_watchdog()
            else:
                self._watch_sync(k)
        if self.heartbeat_ms and k >= self._heartbeat_due:
            self._heartbeat_due = k + self.heartbeat_ms
            out.append(self._heartbeat(self.nmt))
        if k % self._status_ticks == 0 and self.nmt == _OPERATIONAL:
            out.append(self._frame(self.proto.status, self.status_values(), "status"))
        if self._pending:
            out.extend(self._pending)
            self._pending = []
        self.counters.ticks += 1
        return out

    def _cycle(self, k: int, out: list[can.Message], tpdo: bool, watch: bool) -> None:
        """One control cycle: the held command, one model step, the sample and its TPDO."""
        if self.enabled:  # the held command: the one received in the last cycle, if any
            cmd, self._fresh_command = self._fresh_command, None
            if cmd is not None:
                self._check_range(cmd)
                self.device.apply(cmd)
            else:
                if self._awaiting_command:
                    self.counters.deadline_misses += 1  # hold the previous command
                if watch:
                    self._check_watchdog(k)
        self.device.step()
        self._check_limits()
        if self.nmt == _OPERATIONAL:
            samples = self.device.sense()
            why = self._plausibility.check(samples)
            if why:
                self._event(f"sensor implausible: {why}")
                self._trip(FaultCode.SENSOR)
            if tpdo:
                out.append(self._frame(self.proto.sensors, samples, "sensors"))
                self._awaiting_command = self.enabled

    def _check_watchdog(self, k: int) -> None:
        last = self._last_valid_tick if self._last_valid_tick is not None else k
        if k - last >= self.watchdog_ticks:
            self._trip(FaultCode.WATCHDOG, float(k - last))

    def _watch_sync(self, k: int) -> None:
        """The SYNC cycle's watchdog, on the 1 ms clock: no SYNC, or no command, for 0x2000 ms."""
        last = self._last_sync_tick if self._last_sync_tick is not None else self._last_valid_tick
        if last is not None and k - last >= self.watchdog_ticks and FaultCode.WATCHDOG not in self.faults:
            self._event(f"no SYNC for {k - last} ms")
            self._trip(FaultCode.WATCHDOG, float(k - last))
            return
        self._check_watchdog(k)

    def _hold_watchdog(self) -> None:
        """The SYNC cycle's watchdog skips this tick: what it measures from moves with it."""
        if self._last_sync_tick is not None:
            self._last_sync_tick += 1
        if self._last_valid_tick is not None:
            self._last_valid_tick += 1

    def _check_range(self, cmd: Mapping[str, float]) -> None:
        get = cmd.get
        for name, lo, hi in self._cmd_ranges:
            v = get(name)
            if v is not None and not lo <= v <= hi:
                self.counters.range_errors += 1
                self._trip(FaultCode.COMMAND_RANGE, float(v))
                return
        if self.faults:
            self.faults.discard(FaultCode.COMMAND_RANGE)

    def _check_limits(self) -> None:
        active = self.device.limit_faults()
        if not active and not self.faults:
            return  # every tick but a fault's
        for f in active:
            self._trip(FaultCode(f))
        for f in list(self.faults) if self.faults else ():
            if f in (FaultCode.END_STOP, FaultCode.OVER_PRESSURE) and f not in active:
                self.faults.discard(f)  # transient limit faults clear when the limit does

    # -- the object dictionary's live values (read by SDO only) --------------
    def error_register(self) -> int:
        """0x1001 (and the EMCY's error register): generic + manufacturer bit on any fault."""
        return 0x81 if self.faults else 0

    def set_heartbeat_ms(self, ms: int) -> None:
        """0x1017: the next heartbeat one new period from now (0: none)."""
        self.heartbeat_ms = ms
        self._heartbeat_due = self.counters.ticks + ms

    def last_data(self, frame_id: int) -> bytes | None:
        """The data of the last PDO sent (or, for the command, received valid) on ``frame_id``."""
        if frame_id == self._cmd.frame_id:
            return self._last_cmd[1] if self._last_cmd is not None else None
        return self._last_data.get(frame_id)

    # -- frames out ----------------------------------------------------------
    def status_values(self) -> dict[str, float]:
        return {"NmtState": int(self.nmt), "Enabled": int(self.enabled),
                "FailSafe": int(self.fail_safe), "FaultBits": fault_bits(self.faults),
                "DeadlineMisses": self.counters.deadline_misses % 65536,
                "WatchdogTrips": self.counters.watchdog_trips % 256}

    def _frame(self, codec, values: Mapping[str, float], seq: str) -> can.Message:
        n = self._seq[seq]
        self._seq[seq] = (n + 1) % 15  # E2E Profile 1 counter 0..14
        data = codec.encode(values, counter=n)
        self._last_data[codec.frame_id] = data
        return can.Message(arbitration_id=codec.frame_id, data=data, is_extended_id=False)

    def _heartbeat(self, state: NmtState) -> can.Message:
        codec = self.proto.heartbeat
        return can.Message(arbitration_id=codec.frame_id, data=codec.encode({"NmtState": int(state)}),
                           is_extended_id=False)

    def _emcy(self, fault: FaultCode, value: float) -> None:
        codec = self.proto.emcy
        values = {"ErrorCode": EMCY_ERROR_CODE[fault], "ErrorRegister": self.error_register(),
                  "FaultCode": int(fault), "FaultValue": value,
                  "Tick": self.counters.ticks % 65536}
        if fault:  # 0x1003: error code, the fault code as manufacturer information
            self.error_history.insert(0, EMCY_ERROR_CODE[fault] | (int(fault) << 16))
            del self.error_history[board_od.ERROR_HISTORY_LEN:]
        self._pending.append(can.Message(arbitration_id=codec.frame_id, data=codec.encode(values),
                                         is_extended_id=False))
        self.counters.emcy_sent += 1
        self._event(f"EMCY {fault.name} value={value:g}")
