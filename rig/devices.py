"""One description per device, and the registry every other module asks.

A :class:`DeviceSpec` says everything the rig knows about a board: its name and
default node ID, its DBC (and EDS), the module of its emulated board (``Device``
and ``DeviceOptions``), its plant and nominal parameters, the module of its
laws and scenarios, which monitor keys are the reference and the tracking
error (and in which unit), the command scaling of the paper's IMSC, and the
paper reproduction.  Module references are strings (``"pkg.mod"`` or
``"pkg.mod:attr"``) imported on first use, so naming a device imports nothing
heavy, or the objects themselves (a plugin may hand its module).

Devices come from three places, looked up in this order:

- the built-in ones (:data:`BUILTIN`) and those :func:`register` was given;
- installed packages' entry points in the group ``hilrig.devices``
  (``toy = "mypkg.motor:SPEC"``), loaded only when their name is asked for;
- ``module:attr`` paths on the Python path (``get("mypkg.motor:SPEC")``), which
  are also listed in the environment variable :data:`ENV` so that the
  processes a run starts know them too.

Importing this module imports nothing but the standard library and
``rig.errors``: the protocol, the recorder and the firmware all ask it.
"""

from __future__ import annotations

import importlib
import inspect
import logging
import os
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from types import MappingProxyType
from typing import Any, Callable, Mapping

from rig.errors import ConfigError

DEVICE_GROUP = "hilrig.devices"
CONTROLLER_GROUP = "hilrig.controllers"
log = logging.getLogger(__name__)
ENV = "HILRIG_DEVICES"  # comma-separated ``module:attr`` device specs loaded by path

# the built-in boards' folders (firmware_sim/<device>/), found without importing firmware_sim
_BOARDS_DIR = Path(__file__).resolve().parents[1] / "firmware_sim"


@dataclass(frozen=True)
class Axis:
    """One tracked axis: the monitor keys of its reference and of its error (measured - reference)."""

    suffix: str       # "" for a single axis, "_x" / "_y" for two
    reference: str
    error: str


@dataclass(frozen=True)
class DeviceSpec:
    """Everything the rig knows about one device.

    Attributes:
        name: the device's name on the command line, in topics and file names.
        node_id: its default CANopen node ID (the one the DBC is written with).
        dbc: the DBC file: frames named ``<X>_Sensors``, ``_Command``, ``_Status``,
            ``_Heartbeat``, ``_EMCY`` and ``NMT``.
        board: the emulated board's module (path or object) with ``Device`` and
            ``DeviceOptions`` (``Device(params, seed=, options=)``; see
            docs/controllers.md for what a board provides).
        controllers: the module (path or object) with ``LAWS``, ``SCENARIOS``,
            ``DEFAULT_LAW``, ``DEFAULT_SCENARIO`` and ``Controller(law=, scenario=)``.
        eds: the EDS file, or None: generated from the DBC when first needed.
        plant: ``"module:attr"`` of the plant model (for documentation and tools).
        params: ``"module:attr"`` of the nominal parameters.
        tracking: the monitor keys the indices and the viewer read.
        units: the unit of the reference and the tracking error.
        input_scale: command signal -> factor to the paper's unit of IMSC.
        product_code: the identity object's product code (0x1018 sub 2).
        paper_indices: ``"module:attr"`` of the paper's own index function, if any.
        reproduce: the module of the paper reproduction (``rig reproduce``), if any.
        description: one line for listings.
    """

    name: str
    node_id: int
    dbc: Path
    board: Any
    controllers: Any
    eds: Path | None = None
    plant: str | None = None
    params: str | None = None
    tracking: tuple[Axis, ...] = ()
    units: str = ""
    input_scale: Mapping[str, float] = field(default_factory=lambda: MappingProxyType({}))
    product_code: int = 0
    paper_indices: str | None = None
    reproduce: str | None = None
    description: str = ""

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("-", "_").isidentifier():
            raise ConfigError(f"device name {self.name!r}: letters, digits, '_' and '-' only")
        if not 1 <= self.node_id <= 127:
            raise ConfigError(f"device {self.name}: node ID {self.node_id} outside 1..127")
        object.__setattr__(self, "dbc", Path(self.dbc))
        if self.eds is not None:
            object.__setattr__(self, "eds", Path(self.eds))
        object.__setattr__(self, "input_scale", MappingProxyType(dict(self.input_scale)))

    def board_module(self) -> Any:
        return load_object(self.board, f"the board of device {self.name}")

    def controller_module(self) -> Any:
        return load_object(self.controllers, f"the laws of device {self.name}")

    def device_class(self) -> type:
        cls = getattr(self.board_module(), "Device", None)
        if cls is None:
            raise ConfigError(f"{self.board} (device {self.name}) has no Device class")
        return cls

    def laws(self) -> dict[str, Any]:
        return dict(self.controller_module().LAWS)

    def scenarios(self) -> dict[str, Any]:
        return dict(self.controller_module().SCENARIOS)

    def nominal_params(self) -> Any:
        return None if self.params is None else load_object(self.params, f"the parameters of {self.name}")


def load_object(ref: Any, what: str) -> Any:
    """``ref`` itself, or the module / attribute a ``"module"`` or ``"module:attr"`` string names.

    No code is executed beyond the import; a failure says what was tried.
    """
    if not isinstance(ref, str):
        return ref
    module_name, _, attr = ref.partition(":")
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"{what}: cannot import module {module_name!r} (from {ref!r}): {exc}") from exc
    for part in filter(None, attr.split(".")):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ConfigError(f"{what}: module {module_name!r} has no attribute {attr!r} "
                              f"(from {ref!r})") from None
    return obj


def _builtin(name: str, node_id: int, product_code: int, tracking: tuple[Axis, ...], units: str,
             plant: str, description: str, **extra: Any) -> DeviceSpec:
    # one folder per board: firmware_sim/<name>/ holds board.py, plant.py, params.py, the DBC and the EDS;
    # its laws are controllers/<name>/
    folder = _BOARDS_DIR / name
    return DeviceSpec(name=name, node_id=node_id, dbc=folder / f"{name}.dbc", eds=folder / f"{name}.eds",
                      board=f"firmware_sim.{name}.board", controllers=f"controllers.{name}",
                      plant=f"firmware_sim.{name}.plant:{plant}", params=f"firmware_sim.{name}.params:NOMINAL",
                      tracking=tracking, units=units,
                      product_code=product_code, reproduce=f"rig.sim.reproduce.{name}",
                      description=description, **extra)


BUILTIN: tuple[DeviceSpec, ...] = (
    _builtin("hydraulic", 1, 1, (Axis("", "r", "e"),), "m", "HydraulicPlant",
             "servo valve and cylinder (backstepping with a tracking differentiator)",
             # servo valve: +-1 = +-10 V at the amplifier, the paper's IMSC is in V^2
             input_scale={"SpoolCmd": 10.0}, paper_indices="controllers.hydraulic:indices"),
    _builtin("gyro", 2, 2, (Axis("_x", "ref_x", "err_x"), Axis("_y", "ref_y", "err_y")),
             "1 (q0 = 1 um)", "make_stepper", "MEMS gyroscope drive (RBF backstepping)"),
    _builtin("electrostatic", 3, 3, (Axis("", "yd", "z1"),), "1 (x / g0)", "Stepper",
             "electrostatic micro-actuator (barrier Lyapunov function)"),
)
BUILTIN_NAMES: tuple[str, ...] = tuple(s.name for s in BUILTIN)
"""The paper's three devices, in their order everywhere (tables, default recordings)."""

_registry: dict[str, DeviceSpec] = {s.name: s for s in BUILTIN}
_env_loaded: set[str] = set()


def register(spec: DeviceSpec, *, replace: bool = False) -> DeviceSpec:
    """Make ``spec`` known by its name (a different spec under a taken name is refused)."""
    if not isinstance(spec, DeviceSpec):
        raise ConfigError(f"not a DeviceSpec: {spec!r}")
    old = _registry.get(spec.name)
    if old is not None and old is not spec and not replace:
        raise ConfigError(f"device {spec.name!r} is already registered")
    _registry[spec.name] = spec
    return spec


def unregister(name: str) -> None:
    """Forget a registered device (the built-in ones stay)."""
    if name not in BUILTIN_NAMES:
        _registry.pop(name, None)


def _as_spec(obj: Any, where: str) -> DeviceSpec:
    if callable(obj) and not isinstance(obj, DeviceSpec):
        obj = obj()  # a factory: the spec built on demand
    if not isinstance(obj, DeviceSpec):
        raise ConfigError(f"{where} is a {type(obj).__name__}, not a rig.devices.DeviceSpec")
    return obj


def load_path(ref: str) -> DeviceSpec:
    """The spec at ``"module:attr"``, registered, and named in :data:`ENV` for child processes."""
    spec = _as_spec(load_object(ref, f"device {ref!r}"), ref)
    register(spec, replace=_registry.get(spec.name) is spec)
    paths = [p for p in os.environ.get(ENV, "").split(",") if p]
    if ref not in paths:
        os.environ[ENV] = ",".join([*paths, ref])
    _env_loaded.add(ref)
    return spec


def _load_env() -> None:
    for ref in filter(None, os.environ.get(ENV, "").split(",")):
        if ref not in _env_loaded:
            try:
                load_path(ref)
            except ConfigError as exc:  # a stale entry must not take the other devices with it
                _env_loaded.add(ref)
                log.warning("%s names a device that does not load: %s", ENV, exc)


def _entry_point(group: str, name: str) -> Any | None:
    found = entry_points(group=group, name=name)
    return next(iter(found), None)


def get(name: str) -> DeviceSpec:
    """The spec of ``name``: registered, by entry point, or a ``module:attr`` path."""
    if isinstance(name, DeviceSpec):
        return name
    spec = _registry.get(name)
    if spec is not None:
        return spec
    if ":" in name:
        return load_path(name)
    _load_env()
    if name in _registry:
        return _registry[name]
    ep = _entry_point(DEVICE_GROUP, name)
    if ep is not None:
        try:
            loaded = ep.load()
        except Exception as exc:  # a broken plugin: say which
            raise ConfigError(f"device {name!r}: entry point {ep.value!r} ({DEVICE_GROUP}) "
                              f"failed to load: {exc}") from exc
        spec = _as_spec(loaded, f"entry point {ep.value!r} ({DEVICE_GROUP})")
        if spec.name != name:
            raise ConfigError(f"entry point {name!r} ({DEVICE_GROUP}) gives device {spec.name!r}")
        return register(spec)
    raise ConfigError(f"unknown device {name!r}: choose one of {', '.join(names())}, "
                      f"or give module:attr of a DeviceSpec")


def names() -> tuple[str, ...]:
    """Every device known now: built-in, registered, by path and by entry point (none loaded)."""
    _load_env()
    out = list(_registry)
    out += [ep.name for ep in entry_points(group=DEVICE_GROUP) if ep.name not in _registry]
    return tuple(out)


def is_known(name: str) -> bool:
    try:
        get(name)
    except ConfigError:
        return False
    return True


def default_node_ids() -> dict[str, int]:
    """Built-in device -> default node ID."""
    return {s.name: s.node_id for s in BUILTIN}


# --- controllers: the device's own laws, entry points, module:Class paths -----------------------

def controller_factory(device: str, law: str) -> Callable[..., Any] | None:
    """A law that is not one of the device's own: ``module:Class`` or a ``hilrig.controllers``
    entry point; None when ``law`` is neither."""
    if ":" in law:
        return load_object(law, f"controller {law!r}")
    ep = _entry_point(CONTROLLER_GROUP, law)
    if ep is None:
        return None
    try:
        factory = ep.load()
    except Exception as exc:
        raise ConfigError(f"controller {law!r}: entry point {ep.value!r} ({CONTROLLER_GROUP}) "
                          f"failed to load: {exc}") from exc
    return factory


def check_controller_device(factory: Any, device: str, law: str) -> None:
    """A law that names its devices (``devices = ("hydraulic",)``) runs on those only."""
    devices = getattr(factory, "devices", None)
    if devices is not None and device not in devices:
        raise ConfigError(f"controller {law!r} is for {', '.join(devices)}, not {device}")


def instantiate_controller(factory: Any, scenario: Any) -> Any:
    """``factory(scenario=...)`` when it takes a ``scenario`` (the Scenario object), else ``factory()``."""
    try:
        params = inspect.signature(factory).parameters
    except (TypeError, ValueError):
        params = {}
    return factory(scenario=scenario) if "scenario" in params else factory()


def controller_names() -> tuple[str, ...]:
    """The laws installed packages add (entry points of ``hilrig.controllers``)."""
    return tuple(ep.name for ep in entry_points(group=CONTROLLER_GROUP))
