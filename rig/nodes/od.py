"""The boards' CANopen object dictionaries: generated EDS files (CiA 306) and their live values.

One description makes each EDS: the device's DBC (PDO COB-IDs, mappings, cycle
times, signal types and factors) plus the device's spec (identity, :mod:`rig.devices`) and the
firmware's own settings and counters.  The files live beside the DBCs in
``firmware_sim/<device>/<device>.eds``; regenerate them with
``python -m rig.nodes.od`` (a test fails when a file differs from what this
module generates).

:class:`BoardObjects` gives the running firmware's values to the SDO server
(:mod:`rig.nodes.sdo`): values are read when an SDO asks, so nothing here
runs on the 1 kHz tick.
"""

from __future__ import annotations

import io
import math
import sys
from dataclasses import MISSING, dataclass, fields
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

import canopen
from canopen.objectdictionary import ODVariable, ObjectDictionary

from rig import devices
from rig.version import __version__
from rig.protocol import DEVICES, load_database
from rig.states import FAIL_SAFE_FAULTS, SYNC_COB_ID, fault_bits

if TYPE_CHECKING:
    from rig.nodes.device import DeviceFirmware


# CiA 301 data type indices (also the dummy-mapping objects 0x0001..0x0007)
BOOLEAN, INTEGER8, INTEGER16, INTEGER32 = 0x0001, 0x0002, 0x0003, 0x0004
UNSIGNED8, UNSIGNED16, UNSIGNED32 = 0x0005, 0x0006, 0x0007
VISIBLE_STRING, REAL64 = 0x0009, 0x0011
VAR, ARRAY, RECORD = 0x7, 0x8, 0x9

# Manufacturer objects (0x2000 and up)
WATCHDOG_TIME = 0x2000
E2E_ERROR_LIMIT = 0x2001
FAIL_SAFE_FAULT_BITS = 0x2002
SENSOR_STUCK_TIME = 0x2003
AUTO_START = 0x2004
DEVICE_OPTIONS = 0x2010
FIRMWARE_COUNTERS = 0x2020
TPDO_DATA = 0x2100   # + TPDO number - 1: the values of the last TPDO sent
RPDO_DATA = 0x2200   # + RPDO number - 1: the values of the last valid RPDO received

ERROR_HISTORY_LEN = 8  # 0x1003 sub-indices

SYNC_TPDO = 0x1800      # TPDO1 (the sensors): its transmission type (sub 2) picks the cycle
DEVICE_CLOCKED = 0xFE   # transmission type of an event-driven PDO: the board's own 1 ms clock
SYNC_TYPES = range(1, 241)  # synchronous, cyclic: on every n-th SYNC (CiA 301)
EVENT_TYPES = (0xFE, 0xFF)


@dataclass(frozen=True)
class Board:
    """What the DBC does not say about a board."""

    product_code: int
    device_type: int = 0  # 0x1000: no CiA device profile is implemented


def board(device: str) -> Board:
    return Board(product_code=devices.get(device).product_code)


VENDOR_ID = 0x00000000  # not CiA-assigned: an emulator
REVISION = (lambda v: (int(v[0]) << 16) | int(v[1]))(__version__.split("."))


@dataclass(frozen=True)
class Entry:
    """One variable (or sub-index) of the dictionary, as the EDS writes it."""

    name: str
    data_type: int
    access: str
    default: str
    low: int | None = None
    high: int | None = None
    pdo_mapping: bool = False
    factor: float | None = None
    unit: str = ""
    sub: int | None = None  # None: its place in the object


@dataclass(frozen=True)
class Obj:
    index: int
    name: str
    entries: tuple[Entry, ...]
    object_type: int = VAR


def _u8(name: str, value: int, access: str = "const") -> Entry:
    return Entry(name, UNSIGNED8, access, f"0x{value:02X}")


def _u32(name: str, value: int | str, access: str = "ro") -> Entry:
    return Entry(name, UNSIGNED32, access, value if isinstance(value, str) else f"0x{value:08X}")


def _record(index: int, name: str, subs: list[Entry], object_type: int = RECORD) -> Obj:
    return Obj(index, name, (_u8("Highest sub-index supported", len(subs)), *subs), object_type)


def _signal_type(sig: Any) -> int:
    if sig.length == 1:
        return BOOLEAN
    for bits, (signed, unsigned) in ((8, (INTEGER8, UNSIGNED8)), (16, (INTEGER16, UNSIGNED16)),
                                     (32, (INTEGER32, UNSIGNED32))):
        if sig.length <= bits:
            return signed if sig.is_signed else unsigned
    raise ValueError(f"signal {sig.name}: {sig.length} bits do not fit a PDO entry type")


def pdo_layout(message: Any, data_index: int) -> list[tuple[int, int, int]]:
    """The PDO mapping of a DBC message: (index, sub-index, bits) in bit order.

    Each signal maps sub-index n of ``data_index`` (n = its place in start-bit
    order); the bits between signals and after the last, up to the DLC, map
    the dummy objects (UNSIGNED8 on whole bytes, else BOOLEAN).
    """
    out: list[tuple[int, int, int]] = []
    pos = 0

    def fill(to: int) -> None:
        nonlocal pos
        while pos < to:
            if pos % 8 == 0 and to - pos >= 8:
                out.append((UNSIGNED8, 0, 8))
                pos += 8
            else:
                out.append((BOOLEAN, 0, 1))
                pos += 1
    for sub, sig in enumerate(sorted(message.signals, key=lambda s: s.start), start=1):
        if sig.byte_order != "little_endian":
            raise ValueError(f"{message.name}.{sig.name}: a PDO maps little-endian signals only")
        fill(sig.start)
        out.append((data_index, sub, sig.length))
        pos += sig.length
    fill(8 * message.length)
    return out


def _pdo_objects(comm_index: int, map_index: int, data_index: int, message: Any,
                 default_node: int, what: str) -> list[Obj]:
    cob = f"$NODEID+0x{message.frame_id - default_node:X}"
    if comm_index == SYNC_TPDO:  # the cycle: 1 = on every SYNC, 0xFE = the board's own 1 ms clock
        kind = Entry("Transmission type", UNSIGNED8, "rw", f"0x{DEVICE_CLOCKED:02X}", low=1, high=0xFF)
    else:
        kind = _u8("Transmission type", DEVICE_CLOCKED, "ro")
    comm = [_u32("COB-ID", cob), kind]
    if comm_index >= 0x1800:
        comm += [Entry("Inhibit time", UNSIGNED16, "ro", "0", unit="100 us"),
                 Entry("Event timer", UNSIGNED16, "ro", str(message.cycle_time or 0), unit="ms",
                       sub=5)]  # sub 4 is reserved (CiA 301)
    layout = pdo_layout(message, data_index)
    mapping = [_u32(f"Mapped object {i}", (ix << 16) | (sub << 8) | bits)
               for i, (ix, sub, bits) in enumerate(layout, start=1)]
    signals = sorted(message.signals, key=lambda s: s.start)
    for sig in signals:
        if sig.offset:
            raise ValueError(f"{message.name}.{sig.name}: CANopen has no offset; the DBC gives one")
    data = [Entry(sig.name, _signal_type(sig), "ro", "0", pdo_mapping=True,
                  factor=sig.scale if sig.scale != 1 else None, unit=sig.unit or "")
            for sig in signals]
    comm_obj = Obj(comm_index, f"{what} communication parameter",
                   (_u8("Highest sub-index supported", 5 if comm_index >= 0x1800 else 2), *comm),
                   RECORD)
    map_obj = Obj(map_index, f"{what} mapping parameter",
                  (_u8("Number of mapped objects", len(mapping), "ro"), *mapping), RECORD)
    return [comm_obj, map_obj, _record(data_index, f"{what} data ({message.name})", data)]


def _option_entries(device: str) -> list[Entry]:
    """The scenario's device options a board would have as settings (read-only here)."""
    options_cls = devices.get(device).board_module().DeviceOptions
    out = []
    for f in fields(options_cls):
        default = f.default if f.default is not MISSING else None
        if isinstance(default, bool):
            out.append(Entry(f.name, BOOLEAN, "ro", str(int(default))))
        elif isinstance(default, int):
            out.append(Entry(f.name, INTEGER32, "ro", str(default)))
        elif isinstance(default, float) or (default is None and "float" in str(f.type)):
            out.append(Entry(f.name, REAL64, "ro", "nan" if default is None else repr(default)))
        elif isinstance(default, str):
            out.append(Entry(f.name, VISIBLE_STRING, "ro", default))
    return out


def objects(device: str) -> list[Obj]:
    """The object dictionary of ``device``, in index order."""
    from rig.nodes.device import FirmwareConfig, FirmwareCounters
    default_node = devices.get(device).node_id
    db = load_database(device)
    by_role = {m.name.rsplit("_", 1)[-1]: m for m in db.messages}
    board_node = by_role["Sensors"].senders[0]
    ident = board(device)
    cfg = FirmwareConfig()
    objs = [
        Obj(0x1000, "Device type", (_u32("Device type", ident.device_type),)),
        Obj(0x1001, "Error register", (Entry("Error register", UNSIGNED8, "ro", "0"),)),
        # sub 0 takes only 0 (which clears the history), as CiA 301 says
        Obj(0x1003, "Pre-defined error field",
            (Entry("Number of errors", UNSIGNED8, "rw", "0", low=0, high=0),
             *(_u32(f"Standard error field {i}", 0) for i in range(1, ERROR_HISTORY_LEN + 1))),
            ARRAY),
        Obj(0x1005, "COB-ID SYNC", (_u32("COB-ID SYNC", SYNC_COB_ID),)),  # bit 30 clear: consumer
        Obj(0x1008, "Manufacturer device name",
            (Entry("Manufacturer device name", VISIBLE_STRING, "const", board_node),)),
        Obj(0x1009, "Manufacturer hardware version",
            (Entry("Manufacturer hardware version", VISIBLE_STRING, "const", "emulated"),)),
        Obj(0x100A, "Manufacturer software version",
            (Entry("Manufacturer software version", VISIBLE_STRING, "const", f"hilrig {__version__}"),)),
        Obj(0x1014, "COB-ID EMCY",
            (_u32("COB-ID EMCY", f"$NODEID+0x{by_role['EMCY'].frame_id - default_node:X}"),)),
        Obj(0x1017, "Producer heartbeat time",
            (Entry("Producer heartbeat time", UNSIGNED16, "rw", str(by_role["Heartbeat"].cycle_time),
                   low=0, high=65535, unit="ms"),)),
        _record(0x1018, "Identity object",
                [_u32("Vendor-ID", VENDOR_ID), _u32("Product code", ident.product_code),
                 _u32("Revision number", REVISION), _u32("Serial number", 0)]),
        _record(0x1200, "SDO server parameter",
                [_u32("COB-ID client to server", "$NODEID+0x600"),
                 _u32("COB-ID server to client", "$NODEID+0x580")]),
    ]
    pdo = _pdo_objects(0x1400, 0x1600, RPDO_DATA, by_role["Command"], default_node, "RPDO1")
    tpdo1 = _pdo_objects(0x1800, 0x1A00, TPDO_DATA, by_role["Sensors"], default_node, "TPDO1")
    tpdo2 = _pdo_objects(0x1801, 0x1A01, TPDO_DATA + 1, by_role["Status"], default_node, "TPDO2")
    objs += [pdo[0], tpdo1[0], tpdo2[0], pdo[1], tpdo1[1], tpdo2[1]]
    objs += [
        Obj(WATCHDOG_TIME, "Command watchdog time",
            (Entry("Command watchdog time", UNSIGNED16, "rw", str(cfg.watchdog_ticks), low=1,
                   high=60000, unit="ms"),)),
        Obj(E2E_ERROR_LIMIT, "E2E error limit",
            (Entry("E2E error limit", UNSIGNED8, "rw", str(cfg.e2e_error_limit), low=1, high=255),)),
        Obj(FAIL_SAFE_FAULT_BITS, "Fail-safe faults",
            (Entry("Fail-safe faults", UNSIGNED8, "const", str(fault_bits(FAIL_SAFE_FAULTS))),)),
        Obj(SENSOR_STUCK_TIME, "Sensor stuck time",
            (Entry("Sensor stuck time", UNSIGNED16, "ro", "0", unit="ms"),)),
        Obj(AUTO_START, "Auto start", (Entry("Auto start", BOOLEAN, "ro", str(int(cfg.auto_start))),)),
        _record(DEVICE_OPTIONS, "Device options", _option_entries(device)),
        _record(FIRMWARE_COUNTERS, "Firmware counters",
                [_u32(f.name, 0) for f in fields(FirmwareCounters)]),
        tpdo1[2], tpdo2[2], pdo[2],
    ]
    return sorted(objs, key=lambda o: o.index)


def _entry_lines(e: Entry) -> Iterator[str]:
    yield f"ParameterName={e.name}"
    yield f"ObjectType=0x{VAR:X}"
    yield f"DataType=0x{e.data_type:04X}"
    yield f"AccessType={e.access}"
    if e.low is not None:
        yield f"LowLimit={e.low}"
    if e.high is not None:
        yield f"HighLimit={e.high}"
    yield f"DefaultValue={e.default}"
    yield f"PDOMapping={int(e.pdo_mapping)}"
    if e.factor is not None:
        yield f"Factor={e.factor!r}"  # python-canopen's extension: raw * Factor = phys
    if e.unit:
        yield f"Unit={e.unit}"


def eds_text(device: str) -> str:
    """The EDS file of ``device`` (CiA 306, node-relative COB-IDs as ``$NODEID+...``)."""
    db = load_database(device)
    objs = objects(device)
    mandatory = [o for o in objs if o.index in (0x1000, 0x1001, 0x1018)]
    optional = [o for o in objs if o not in mandatory and o.index < 0x2000]
    manufacturer = [o for o in objs if o.index >= 0x2000]
    lines = ["[FileInfo]", f"FileName={device}.eds", "FileVersion=1", "FileRevision=0",
             "EDSVersion=4.0", f"Description=hilrig {device} board (emulated)",
             "CreatedBy=python -m rig.nodes.od (from the DBC; do not edit)", "",
             "[DeviceInfo]", "VendorName=hilrig", f"VendorNumber=0x{VENDOR_ID:08X}",
             f"ProductName={db.nodes[1].comment or device}",
             f"ProductNumber=0x{board(device).product_code:08X}",
             f"RevisionNumber=0x{REVISION:08X}", "OrderCode=",
             *(f"BaudRate_{r}={int(r == 1000)}" for r in (10, 20, 50, 125, 250, 500, 800, 1000)),
             "SimpleBootUpMaster=0", "SimpleBootUpSlave=0", "Granularity=0",
             "DynamicChannelsSupported=0", "GroupMessaging=0", "NrOfRXPDO=1", "NrOfTXPDO=2",
             "LSS_Supported=0", "", "[DummyUsage]",
             *(f"Dummy{i:04d}={int(i in (BOOLEAN, UNSIGNED8))}" for i in range(1, 8)), "",
             "[Comments]", "Lines=0", ""]
    for section, group in (("MandatoryObjects", mandatory), ("OptionalObjects", optional),
                           ("ManufacturerObjects", manufacturer)):
        lines += [f"[{section}]", f"SupportedObjects={len(group)}",
                  *(f"{i}=0x{o.index:04X}" for i, o in enumerate(group, start=1)), ""]
    for o in objs:
        if o.object_type == VAR:
            lines += [f"[{o.index:04X}]", *_entry_lines(o.entries[0]), ""]
            continue
        lines += [f"[{o.index:04X}]", f"ParameterName={o.name}", f"ObjectType=0x{o.object_type:X}",
                  f"SubNumber={len(o.entries)}", ""]
        for place, e in enumerate(o.entries):
            sub = place if e.sub is None else e.sub
            lines += [f"[{o.index:04X}sub{sub:X}]", *_entry_lines(e), ""]
    return "\n".join(lines)


def eds_path(device: str) -> Path | None:
    """The EDS file of ``device`` (None: its spec ships none, :func:`load_od` generates it)."""
    return devices.get(device).eds


@lru_cache(maxsize=None)
def load_od(device: str, node_id: int) -> ObjectDictionary:
    """``device``'s EDS parsed by ``canopen.import_od`` at ``node_id`` (shared: read only)."""
    path = eds_path(device)
    if path is not None:
        return canopen.import_od(str(path), node_id)
    source = io.StringIO(eds_text(device))
    source.name = f"{device}.eds"  # canopen picks the format by the name's suffix
    return canopen.import_od(source, node_id)


class BoardObjects:
    """The live values of one firmware's dictionary, for the SDO server.

    ``read`` returns a variable's value (None: the EDS default); ``write``
    applies a checked value or raises ``SdoAbortedError``.
    """

    def __init__(self, fw: "DeviceFirmware") -> None:
        self.fw = fw
        db = fw.proto.database
        self._pdo = {index: db.get_message_by_frame_id(codec.frame_id) for index, codec in
                     ((TPDO_DATA, fw.proto.sensors), (TPDO_DATA + 1, fw.proto.status),
                      (RPDO_DATA, fw.proto.command))}

    def read(self, var: ODVariable) -> Any:
        fw, ix, sub = self.fw, var.index, var.subindex
        if ix == 0x1001:
            return fw.error_register()
        if ix == 0x1003:
            if sub == 0:
                return len(fw.error_history)
            if sub > len(fw.error_history):
                raise canopen.SdoAbortedError(0x08000024)  # no data available
            return fw.error_history[sub - 1]
        if ix == 0x1017:
            return fw.heartbeat_ms
        if ix == SYNC_TPDO and sub == 2:
            return fw.tpdo_type
        if ix == 0x1400 and sub == 2:  # the command acts at the next SYNC in sync mode
            return 1 if fw.sync_mode else DEVICE_CLOCKED
        if ix == WATCHDOG_TIME:
            return fw.watchdog_ticks
        if ix == E2E_ERROR_LIMIT:
            return fw.e2e_error_limit
        if ix == SENSOR_STUCK_TIME:
            return fw.sensor_stuck_ticks or 0
        if ix == AUTO_START:
            return fw.config.auto_start
        if ix == DEVICE_OPTIONS and sub:
            value = getattr(getattr(fw.device, "options", None), var.name, None)
            return math.nan if value is None and var.data_type == REAL64 else value
        if ix == FIRMWARE_COUNTERS and sub:
            return getattr(fw.counters, var.name) % (1 << 32)
        if ix in self._pdo and sub:
            message = self._pdo[ix]
            data = fw.last_data(message.frame_id)
            if data is None:
                return 0  # none sent (received) yet
            return int(message.decode(data, decode_choices=False, scaling=False)[var.name])
        return None

    def write(self, var: ODVariable, value: Any) -> None:
        fw, ix = self.fw, var.index
        if ix == 0x1003:
            fw.error_history.clear()  # only 0 is in range (the EDS's limits)
        elif ix == 0x1017:
            fw.set_heartbeat_ms(int(value))
        elif ix == SYNC_TPDO and var.subindex == 2:
            if int(value) not in SYNC_TYPES and int(value) not in EVENT_TYPES:
                raise canopen.SdoAbortedError(0x06090030)  # 241..253: reserved or RTR-only
            fw.set_tpdo_type(int(value))
        elif ix == WATCHDOG_TIME:
            fw.watchdog_ticks = int(value)
        elif ix == E2E_ERROR_LIMIT:
            fw.e2e_error_limit = int(value)
        else:
            raise canopen.SdoAbortedError(0x08000020)  # cannot be stored


def main(argv: list[str] | None = None) -> int:
    """Write (or with ``--check``, compare) every board's EDS file."""
    check = "--check" in (argv if argv is not None else sys.argv[1:])
    stale = []
    for device in DEVICES:
        path, text = eds_path(device), eds_text(device)
        if check:
            if not path.exists() or path.read_text() != text:
                stale.append(str(path))
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
            print(f"wrote {path}")
    if stale:
        print("stale (run python -m rig.nodes.od): " + ", ".join(stale), file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
