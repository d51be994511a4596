"""The cycle, device states and fault codes shared by the firmware, the controller and the DBCs.

The DBCs' value tables carry the same numbers (a test checks they agree).
"""

from __future__ import annotations

from enum import IntEnum

TICK_NS = 1_000_000  # the firmware's 1 kHz cycle: one sensor frame (TPDO1) per tick
TICK_S = TICK_NS / 1e9
SYNC_COB_ID = 0x080  # CiA 301 SYNC: exactly 0x080 (a board's EMCY is 0x080 + node)


class NmtState(IntEnum):
    """CANopen NMT states, as the heartbeat frame carries them."""

    BOOT_UP = 0
    STOPPED = 4
    OPERATIONAL = 5
    PRE_OPERATIONAL = 127


class NmtCommand(IntEnum):
    """CANopen NMT command specifiers (frame 0x000, byte 0)."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class FaultCode(IntEnum):
    """Fault codes: EMCY ``FaultCode`` values and the bit numbers of ``FaultBits``."""

    NONE = 0
    WATCHDOG = 1
    ELECTRODE_CONTACT = 2
    END_STOP = 3
    OVER_PRESSURE = 4
    COMMAND_RANGE = 5
    E2E = 6
    SENSOR = 7


# CANopen emergency error codes (EEC) per fault, CiA 301 classes.
EMCY_ERROR_CODE = {
    FaultCode.NONE: 0x0000,             # error reset / no error
    FaultCode.WATCHDOG: 0x8130,         # life guard / heartbeat error
    FaultCode.ELECTRODE_CONTACT: 0x5000,  # device hardware
    FaultCode.END_STOP: 0xFF03,         # manufacturer specific
    FaultCode.OVER_PRESSURE: 0xFF04,    # manufacturer specific
    FaultCode.COMMAND_RANGE: 0x8200,    # protocol error: PDO length / value
    FaultCode.E2E: 0x8210,              # PDO not processed
    FaultCode.SENSOR: 0x7300,           # sensor
}

# Faults that put the device into its fail-safe state (latched until reset): a board that
# cannot trust its own sensor must not act on it (a stuck gap reading drove the plate into
# the electrode in the fault campaign).
FAIL_SAFE_FAULTS = frozenset({FaultCode.WATCHDOG, FaultCode.ELECTRODE_CONTACT, FaultCode.SENSOR})


def fault_bits(faults: "set[int] | frozenset[int]") -> int:
    """The ``FaultBits`` word for a set of fault codes."""
    bits = 0
    for f in faults:
        if f:
            bits |= 1 << int(f)
    return bits


def faults_from_bits(bits: int) -> set[FaultCode]:
    return {f for f in FaultCode if f and bits & (1 << int(f))}
