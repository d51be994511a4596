"""Names to implementations: devices, controllers, scenarios (lazy imports)."""

from __future__ import annotations

import importlib
from types import ModuleType

from rig.errors import ConfigError

DEVICES = ("hydraulic", "gyro", "electrostatic")


def _module(package: str, device: str) -> ModuleType:
    if device not in DEVICES:
        raise ConfigError(f"unknown device {device!r}: choose one of {', '.join(DEVICES)}")
    return importlib.import_module(f"{package}.{device}")


def device_module(device: str) -> ModuleType:
    return _module("firmware_sim.devices", device)


def controller_module(device: str) -> ModuleType:
    return _module("controllers", device)


def device_class(device: str) -> type:
    mod = device_module(device)
    cls = getattr(mod, "Device", None)
    if cls is None:
        raise ConfigError(f"firmware_sim.devices.{device} has no Device class")
    return cls


def laws(device: str) -> dict:
    return dict(controller_module(device).LAWS)


def scenarios(device: str) -> dict:
    return dict(controller_module(device).SCENARIOS)


def resolve(device: str, law: str | None, scenario: str | None) -> tuple[str, str]:
    """Default and check a law and a scenario name for a device."""
    mod = controller_module(device)
    law = law or mod.DEFAULT_LAW
    scenario = scenario or mod.DEFAULT_SCENARIO
    if law not in mod.LAWS:
        raise ConfigError(f"unknown controller {law!r} for {device}: "
                          f"choose one of {', '.join(mod.LAWS)}")
    if scenario not in mod.SCENARIOS:
        raise ConfigError(f"unknown scenario {scenario!r} for {device}: "
                          f"choose one of {', '.join(mod.SCENARIOS)}")
    return law, scenario


def make_controller(device: str, law: str | None = None, scenario: str | None = None):
    law, scenario = resolve(device, law, scenario)
    return controller_module(device).Controller(law=law, scenario=scenario)


def make_device(device: str, scenario: str | None = None, *, seed: int = 0,
                options: dict | None = None, params: object | None = None):
    """The emulated board with the scenario's device options (and overrides); ``params``: its true parameters."""
    mod = device_module(device)
    merged: dict = {}
    if scenario is not None:
        merged.update(scenarios(device)[scenario].device_options)
    merged.update(options or {})
    opts = mod.DeviceOptions.from_mapping(merged)
    return mod.Device(params, seed=seed, options=opts)


def model_dt(device: str) -> float:
    """Model time per 1 ms tick."""
    return float(make_device(device).dt)


def device_frame_ids(node_ids: dict[str, int] | None = None) -> dict[str, list[int]]:
    """Every frame ID each device's protocol uses (for faults by device)."""
    from rig.protocol import load_protocol
    out: dict[str, list[int]] = {}
    for dev in DEVICES:
        proto = load_protocol(dev, node_id=(node_ids or {}).get(dev))
        out[dev] = sorted(c.frame_id for c in (proto.sensors, proto.command, proto.status,
                                               proto.heartbeat, proto.emcy))
    return out
