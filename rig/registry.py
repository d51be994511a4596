"""Names to implementations: devices, controllers, scenarios (lazy imports).

What each device is comes from its :class:`rig.devices.DeviceSpec`; this module
builds the objects.  A law is one of the device's own (``LAWS``), a
``module:Class`` on the Python path, or a ``hilrig.controllers`` entry point.
"""

from __future__ import annotations

from typing import Any

from rig import devices as _devices
from rig.errors import ConfigError

DEVICES = _devices.BUILTIN_NAMES


def device_module(device: str) -> Any:
    return _devices.get(device).board_module()


def controller_module(device: str) -> Any:
    return _devices.get(device).controller_module()


def device_class(device: str) -> type:
    return _devices.get(device).device_class()


def laws(device: str) -> dict:
    return dict(controller_module(device).LAWS)


def scenarios(device: str) -> dict:
    return dict(controller_module(device).SCENARIOS)


def resolve(device: str, law: str | None, scenario: str | None) -> tuple[str, str]:
    """Default and check a law and a scenario name for a device."""
    mod = controller_module(device)
    law = law or mod.DEFAULT_LAW
    scenario = scenario or mod.DEFAULT_SCENARIO
    if law not in mod.LAWS and _external_law(device, law) is None:
        raise ConfigError(f"unknown controller {law!r} for {device}: "
                          f"choose one of {', '.join((*mod.LAWS, *_devices.controller_names()))}, "
                          f"or give module:Class")
    if scenario not in mod.SCENARIOS:
        raise ConfigError(f"unknown scenario {scenario!r} for {device}: "
                          f"choose one of {', '.join(mod.SCENARIOS)}")
    return law, scenario


def _external_law(device: str, law: str) -> Any | None:
    factory = _devices.controller_factory(device, law)
    if factory is not None:
        _devices.check_controller_device(factory, device, law)
    return factory


def make_controller(device: str, law: str | None = None, scenario: str | None = None):
    law, scenario = resolve(device, law, scenario)
    mod = controller_module(device)
    if law in mod.LAWS:
        return mod.Controller(law=law, scenario=scenario)
    return _devices.instantiate_controller(_external_law(device, law), mod.SCENARIOS[scenario])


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
    for dev in _devices.names():
        proto = load_protocol(dev, node_id=(node_ids or {}).get(dev))
        out[dev] = sorted(c.frame_id for c in (proto.sensors, proto.command, proto.status,
                                               proto.heartbeat, proto.emcy))
    return out


def side_ids(device: str, node_id: int | None = None) -> dict[str, set[int]]:
    """Frame IDs sent by each side of one device's protocol (SDO: each side its half; SYNC: the master)."""
    from rig.protocol import load_protocol
    from rig.states import SYNC_COB_ID
    p = load_protocol(device, node_id=node_id)
    return {"device": {p.sensors.frame_id, p.status.frame_id, p.heartbeat.frame_id, p.emcy.frame_id,
                       0x580 + p.node_id},
            "controller": {p.command.frame_id, p.nmt.frame_id, SYNC_COB_ID, 0x600 + p.node_id}}
