"""FMU plants: any FMI 2.0 co-simulation FMU as the plant of a generic board.

    rig device fmu --fmu model.fmu --map map.toml [bus flags]

The map file (TOML) names the board and which FMU variables are its sensors
and commands; the frames are those of a DBC it names, or of one generated from
the map (written beside it as ``<map>.dbc``)::

    name = "msd"          # the device's name (default "fmu")
    node_id = 5           # default 5
    fmu = "model.fmu"     # optional; --fmu overrides; relative to the map file
    # dbc = "msd.dbc"     # optional: frames <X>_Sensors, _Command (with Enable, ResetFault), ...
    duration = 5.0        # the scenario's length, model time (s)
    start = {k = 40.0}    # FMU parameters set before initialisation
    sensor = [{signal = "Position", variable = "x", min = -0.5, max = 0.5, unit = "m"}]
    # the fail-safe output of each command: safe (default 0)
    command = [{signal = "Force", variable = "F", min = -20.0, max = 20.0, unit = "N", safe = 0.0}]
    reference = {value = 0.1}  # what the generic law "pi" tracks on the first sensor;
                               # or {offset, amplitude, freq (Hz)} for a sine
    law = {kp = 50.0, ki = 20.0}

(``[[sensor]]`` / ``[[command]]`` tables say the same, one per signal.)

A generated DBC packs each signal in 16 signed bits (no offset, as CANopen), up to
three sensors and three commands (8-byte classic frames).
"""

from __future__ import annotations

import math
import os
import tomllib
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Mapping

from rig import devices
from rig.errors import ConfigError

DEFAULT_NODE_ID = 5
MAX_SIGNALS = 3  # 16-bit signals after the E2E header (2 bytes) in an 8-byte frame
_STATE_TABLE = '127 "PreOperational" 5 "Operational" 4 "Stopped" 0 "BootUp"'
_FAULT_TABLE = ('7 "SensorFault" 6 "E2EErrors" 5 "CommandOutOfRange" 4 "OverPressure" 3 "EndStop" '
                '2 "ElectrodeContact" 1 "Watchdog" 0 "None"')


def _channels(tables: Any, what: str, command: bool) -> tuple:
    from firmware_sim.fmu.board import Channel
    if not isinstance(tables, list) or not tables:
        raise ConfigError(f"the map needs [[{what}]] tables")
    if len(tables) > MAX_SIGNALS:
        raise ConfigError(f"at most {MAX_SIGNALS} [[{what}]] signals fit a generated frame, got {len(tables)}")
    out = []
    for t in tables:
        try:
            ch = Channel(signal=str(t["signal"]), variable=str(t["variable"]), minimum=float(t["min"]),
                         maximum=float(t["max"]), unit=str(t.get("unit", "")), safe=float(t.get("safe", 0.0)))
        except KeyError as exc:
            raise ConfigError(f"[[{what}]] {t.get('signal', '?')}: missing {exc.args[0]!r}") from None
        if not ch.minimum < ch.maximum:
            raise ConfigError(f"[[{what}]] {ch.signal}: min must be below max")
        if command and not ch.minimum <= ch.safe <= ch.maximum:
            raise ConfigError(f"[[{what}]] {ch.signal}: safe {ch.safe} outside [{ch.minimum}, {ch.maximum}]")
        out.append(ch)
    return tuple(out)


def _signal_line(ch: Any, start: int, receiver: str) -> str:
    # signed, no offset (a CANopen PDO has none): the larger end of the range sets the LSB
    scale = max(abs(ch.minimum), abs(ch.maximum)) / 32767
    return (f' SG_ {ch.signal} : {start}|16@1- ({scale!r},0) [{ch.minimum!r}|{ch.maximum!r}] '
            f'"{ch.unit}" {receiver}')


def generate_dbc(name: str, node_id: int, sensors: tuple, commands: tuple) -> str:
    """The DBC of a generic board: the built-in boards' frame roles, IDs and E2E, the map's signals."""
    p, board = name.upper().replace("-", "_")[:8], f"{name.title().replace('-', '')}Board"
    ids = {"Sensors": 0x180 + node_id, "Command": 0x200 + node_id, "Status": 0x280 + node_id,
           "Heartbeat": 0x700 + node_id, "EMCY": 0x080 + node_id}
    lines = ['VERSION ""', "", "", "NS_ :", "\tCM_", "\tBA_DEF_", "\tBA_", "\tVAL_", "\tBA_DEF_DEF_", "",
             "BS_:", "", f"BU_: Controller {board}", "",
             f"BO_ {ids['Sensors']} {p}_Sensors: {2 + 2 * len(sensors)} {board}",
             ' SG_ CRC : 0|8@1+ (1,0) [0|255] "" Controller',
             ' SG_ Counter : 8|4@1+ (1,0) [0|14] "" Controller',
             *(_signal_line(ch, 16 + 16 * i, "Controller") for i, ch in enumerate(sensors)), "",
             f"BO_ {ids['Command']} {p}_Command: {2 + 2 * len(commands)} Controller",
             f' SG_ CRC : 0|8@1+ (1,0) [0|255] "" {board}',
             f' SG_ Counter : 8|4@1+ (1,0) [0|14] "" {board}',
             f' SG_ Enable : 12|1@1+ (1,0) [0|1] "" {board}',
             f' SG_ ResetFault : 13|1@1+ (1,0) [0|1] "" {board}',
             *(_signal_line(ch, 16 + 16 * i, board) for i, ch in enumerate(commands)), "",
             f"BO_ {ids['Status']} {p}_Status: 7 {board}",
             *(f' SG_ {s} "" Controller' for s in (
                 "CRC : 0|8@1+ (1,0) [0|255]", "Counter : 8|4@1+ (1,0) [0|14]", "Enabled : 12|1@1+ (1,0) [0|1]",
                 "FailSafe : 13|1@1+ (1,0) [0|1]", "NmtState : 16|8@1+ (1,0) [0|255]",
                 "FaultBits : 24|8@1+ (1,0) [0|255]", "DeadlineMisses : 32|16@1+ (1,0) [0|65535]",
                 "WatchdogTrips : 48|8@1+ (1,0) [0|255]")), "",
             f"BO_ {ids['Heartbeat']} {p}_Heartbeat: 1 {board}",
             ' SG_ NmtState : 0|8@1+ (1,0) [0|255] "" Controller', "",
             f"BO_ {ids['EMCY']} {p}_EMCY: 8 {board}",
             ' SG_ ErrorCode : 0|16@1+ (1,0) [0|65535] "" Controller',
             ' SG_ ErrorRegister : 16|8@1+ (1,0) [0|255] "" Controller',
             ' SG_ FaultCode : 24|8@1+ (1,0) [0|255] "" Controller',
             ' SG_ FaultValue : 32|16@1- (0.1,0) [-3276.7|3276.7] "" Controller',
             ' SG_ Tick : 48|16@1+ (1,0) [0|65535] "ms" Controller', "",
             "BO_ 0 NMT: 2 Controller",
             f' SG_ Command : 0|8@1+ (1,0) [0|255] "" {board}',
             f' SG_ NodeId : 8|8@1+ (1,0) [0|127] "" {board}', "",
             f'CM_ "hilrig generic FMU board {name} (generated from its map), default node {node_id}.";',
             f'CM_ BU_ {board} "FMU plant {name} behind the generic board firmware.";',
             'CM_ BU_ Controller "The rig controller (CANopen NMT master).";',
             'BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;', 'BA_DEF_ BO_ "E2EProfile" INT 0 1;',
             'BA_DEF_DEF_ "GenMsgCycleTime" 0;', 'BA_DEF_DEF_ "E2EProfile" 0;']
    cycle = {"Sensors": (1, 1), "Command": (1, 1), "Status": (100, 1), "Heartbeat": (100, 0), "EMCY": (0, 0)}
    for role, (ms, e2e) in cycle.items():
        lines += [f'BA_ "GenMsgCycleTime" BO_ {ids[role]} {ms};', f'BA_ "E2EProfile" BO_ {ids[role]} {e2e};']
    lines += ['BA_ "GenMsgCycleTime" BO_ 0 0;', 'BA_ "E2EProfile" BO_ 0 0;',
              f"VAL_ {ids['Status']} NmtState {_STATE_TABLE} ;", f"VAL_ {ids['Heartbeat']} NmtState {_STATE_TABLE} ;",
              f"VAL_ {ids['EMCY']} FaultCode {_FAULT_TABLE} ;"]
    return "\n".join(lines) + "\n"


class GenericPI:
    """PI from the first sensor to the first command, clipped to its range (the map's [law])."""

    def __init__(self, kp: float = 1.0, ki: float = 0.0, lo: float = -math.inf, hi: float = math.inf) -> None:
        self.kp, self.ki, self.lo, self.hi = kp, ki, lo, hi
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0

    def step(self, y: float, r: float, dt: float) -> float:
        e = r - y
        u = self.kp * e + self.ki * (self.integral + e * dt)
        if self.lo < u < self.hi:
            self.integral += e * dt  # anti-windup: no integration at the rail
        return min(max(u, self.lo), self.hi)


def _laws_module(cfg: Any, doc: Mapping[str, Any]) -> SimpleNamespace:
    from controllers.references import Constant, Sine
    from controllers.scenario import Scenario

    ref = doc.get("reference", {})
    reference = Sine(float(ref.get("offset", 0.0)), float(ref["amplitude"]), 2 * math.pi * float(ref.get("freq", 1.0))) \
        if "amplitude" in ref else Constant(float(ref.get("value", 0.0)))
    scenarios = {"map": Scenario("map", reference, float(doc.get("duration", 5.0)), "the map's reference",
                                 skip=float(doc.get("skip", 0.0)))}
    gains = {k: float(v) for k, v in doc.get("law", {}).items()}
    sensor, command = cfg.sensors[0], cfg.commands[0]
    dt = cfg.dt

    class Controller:
        """The generic PI on the map's first sensor and first command."""

        def __init__(self, law: str = "pi", scenario: str = "map", **options: Any) -> None:
            self.scenario = scenarios[scenario]
            self.law = GenericPI(**{**gains, **options}, lo=command.minimum, hi=command.maximum)
            self.dt = dt
            self.reset()

        def reset(self) -> None:
            self.law.reset()
            self._monitor: dict[str, float] = {}

        def step(self, sensors: Mapping[str, float], k: int) -> dict[str, float]:
            r = self.scenario.reference(k * dt)[0]
            y = sensors[sensor.signal]
            u = self.law.step(y, r, dt)
            self._monitor = {"r": r, "e": y - r, "u": u}
            return {command.signal: u, **{c.signal: c.safe for c in cfg.commands[1:]}}

        def monitor(self) -> dict[str, float]:
            return dict(self._monitor)

    return SimpleNamespace(LAWS={"pi": GenericPI}, DEFAULT_LAW="pi", SCENARIOS=scenarios,
                           DEFAULT_SCENARIO="map", Controller=Controller)


def load_map(map_path: str | os.PathLike, fmu: str | os.PathLike | None = None) -> devices.DeviceSpec:
    """The DeviceSpec of an FMU board from its map file (and the FMU, if not named in the map)."""
    from firmware_sim.fmu import board as board_mod

    map_path = Path(map_path)
    try:
        doc = tomllib.loads(map_path.read_text())
    except OSError as exc:
        raise ConfigError(f"cannot read FMU map {map_path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"FMU map {map_path} is not valid TOML: {exc}") from exc
    fmu_path = Path(fmu) if fmu is not None else (map_path.parent / doc["fmu"] if "fmu" in doc else None)
    if fmu_path is None:
        raise ConfigError("no FMU: give --fmu or fmu = \"...\" in the map")
    if not fmu_path.exists():
        raise ConfigError(f"FMU {fmu_path} does not exist")
    name = str(doc.get("name", "fmu"))
    node_id = int(doc.get("node_id", DEFAULT_NODE_ID))
    sensors = _channels(doc.get("sensor"), "sensor", command=False)
    commands = _channels(doc.get("command"), "command", command=True)
    cfg = board_mod.FmuConfig(name=name, fmu=str(fmu_path.resolve()), sensors=sensors, commands=commands,
                              dt=float(doc.get("dt", 1e-3)),
                              start_values=tuple((str(k), float(v)) for k, v in doc.get("start", {}).items()))
    if "dbc" in doc:
        dbc = map_path.parent / doc["dbc"]
    else:
        dbc = map_path.with_suffix(".dbc")
        text = generate_dbc(name, node_id, sensors, commands)
        if not dbc.exists() or dbc.read_text() != text:
            dbc.write_text(text)
    board = SimpleNamespace(Device=board_mod.board(cfg), DeviceOptions=board_mod.DeviceOptions, config=cfg)
    return devices.DeviceSpec(name=name, node_id=node_id, dbc=dbc, board=board,
                              controllers=_laws_module(cfg, doc), tracking=(devices.Axis("", "r", "e"),),
                              units=sensors[0].unit, plant=f"FMU {fmu_path.name}",
                              description=f"FMU {fmu_path.name} behind the generic board")


def register(map_path: str | os.PathLike, fmu: str | os.PathLike | None = None) -> devices.DeviceSpec:
    """Load the map and make its device known by name (replacing an FMU board of that name)."""
    return devices.register(load_map(map_path, fmu), replace=True)
