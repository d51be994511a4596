"""Opening any python-can bus from python-can's own settings, and the CLI flags for it.

Precedence per setting: arguments (CLI flags), then the environment
(``CAN_INTERFACE``, ``CAN_CHANNEL``, ``CAN_BITRATE``, ``CAN_CONFIG`` as JSON),
then python-can's config file (``config_file``, else ``~/can.conf``,
``/etc/can.conf``, ``~/.can``, ``~/.canrc``), as ``can.util.load_config``
merges them.  With no interface anywhere: the embedded bus ``hilrig`` on
channel ``rig0`` (joining the running bus's settings, or starting it at
1 Mbit/s classic CAN in ``bitrate`` timing).
"""

from __future__ import annotations

import argparse
import inspect
import json
import socket
from typing import Any

import can
import can.interfaces
import can.util

from rig.errors import BusOpenError

EMBEDDED = "hilrig"
_EMBEDDED_CLASS = ("rig.bus.embedded.client", "EmbeddedBus")
_GENERIC_OPTIONS = frozenset({"receive_own_messages", "can_filters", "data_bitrate", "timing"})
_VCAN_HINT = ("create it: sudo modprobe vcan && sudo ip link add dev {ch} type vcan && "
              "sudo ip link set up {ch}")


def _ensure_registered() -> None:
    """Make ``hilrig`` known to python-can when this package runs uninstalled.

    Installed, the ``can.interface`` entry point registers it; from a source
    tree (PYTHONPATH) python-can has not seen that entry point.
    """
    if EMBEDDED not in can.interfaces.BACKENDS:
        can.interfaces.BACKENDS[EMBEDDED] = _EMBEDDED_CLASS
        valid = frozenset(can.interfaces.BACKENDS)
        can.interfaces.VALID_INTERFACES = valid
        can.util.VALID_INTERFACES = valid  # load_config checks its own imported copy


def _first(sources: list[dict[str, Any]], *keys: str) -> Any:
    for source in sources:
        for key in keys:
            if source.get(key) not in (None, ""):
                return source[key]
    return None


def _resolve(given: dict[str, Any], config_file: str | None,
             context: str | None) -> dict[str, Any]:
    try:
        sources = [given, can.rc]
        if context:
            sources.append(can.util.load_environment_config(context))
        sources.append(can.util.load_environment_config())
        if context:
            sources.append(can.util.load_file_config(config_file, context))
        sources.append(can.util.load_file_config(config_file))
    except json.JSONDecodeError as exc:
        raise BusOpenError(f"CAN_CONFIG is not valid JSON ({exc}); e.g. CAN_CONFIG="
                       f"'{{\"receive_own_messages\": true}}'") from exc
    interface = _first(sources, "interface", "bustype") or EMBEDDED
    channel = _first(sources, "channel")
    if channel is None and interface == EMBEDDED:
        channel = "rig0"
    config = dict(given, interface=interface, channel=channel)
    try:
        return dict(can.util.load_config(path=config_file, config=config, context=context))
    except NotImplementedError as exc:  # CanInterfaceNotImplementedError too
        known = ", ".join(sorted(can.interfaces.VALID_INTERFACES))
        raise BusOpenError(f"unknown CAN interface {interface!r}; known: {known}") from exc
    except (ValueError, TypeError) as exc:
        raise BusOpenError(f"bad CAN bus setting for interface {interface!r}: {exc}") from exc


def _check_options(interface: str, options: dict[str, Any]) -> None:
    """Refuse option names the bus class does not take (typos fail loudly)."""
    if not options:
        return
    try:
        from can.interface import _get_class_for_interface
        params = inspect.signature(_get_class_for_interface(interface).__init__).parameters
    except Exception:  # the class cannot load: opening will say why
        return
    known = _GENERIC_OPTIONS | {n for n, p in params.items()
                                if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)}
    ignored: frozenset[str] = frozenset()
    if interface == EMBEDDED:  # it takes and ignores what python-can's tools pass to any bus
        from rig.bus.embedded.client import PYTHON_CAN_GENERIC as ignored
    unknown = sorted(set(options) - known - ignored)
    if unknown:
        raise BusOpenError(f"unknown option(s) {', '.join(unknown)} for CAN interface "
                       f"{interface!r}; it takes: {', '.join(sorted(known - {'self'}))}")


def _hint(interface: str, channel: Any, exc: BaseException) -> str:
    if interface == "socketcan":
        try:
            socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        except (AttributeError, OSError):
            return ("this kernel has no SocketCAN (AF_CAN); use a Linux host with the vcan or "
                    "can modules, or the embedded bus: --interface hilrig")
        if isinstance(exc, OSError) and exc.errno == 19 or "No such device" in str(exc):
            return (f"no network device {channel!r}; "
                    + _VCAN_HINT.format(ch=channel if str(channel).startswith("vcan")
                                        else "vcan0"))
        return f"check `ip link show {channel}` (up? permissions?)"
    if interface == EMBEDDED:
        if isinstance(exc, ValueError):  # ConfigError: a bad setting
            return "fix that flag, CAN_* variable or config-file entry"
        return "see `rig bus stats` and the server log in the runtime directory"
    return f"check the {interface} driver is installed and the device {channel!r} is plugged in"


def open_bus(interface: str | None = None, channel: Any = None, bitrate: int | None = None,
             fd: bool | None = None, *, config_file: str | None = None,
             data_bitrate: int | None = None, timing: Any = None,
             receive_own_messages: bool | None = None, can_filters: Any = None,
             config_context: str | None = None, **options: Any) -> can.BusABC:
    """Open a python-can bus from arguments, environment and config file.

    ``options`` are further keyword arguments of the chosen interface's bus
    class; a name it does not take raises :class:`BusOpenError`.  ``timing``:
    ``"ideal"``/``"bitrate"`` for the embedded bus, else a ``can.BitTiming``.

    Raises:
        BusOpenError: (a ``can.CanInitializationError``) one line saying what
            was tried and what to do, from the driver's error.
    """
    _ensure_registered()
    named = {"bitrate": bitrate, "fd": fd, "data_bitrate": data_bitrate, "timing": timing,
             "receive_own_messages": receive_own_messages, "can_filters": can_filters}
    given = {k: v for k, v in {"interface": interface, "channel": channel, **named,
                               **options}.items() if v is not None}
    config = _resolve(given, config_file, config_context)
    iface, ch = config.pop("interface"), config.pop("channel")
    _check_options(iface, options)
    if isinstance(config.get("timing"), str) and iface != EMBEDDED:
        raise BusOpenError(f"timing {config['timing']!r} (ideal|bitrate) applies to the embedded "
                       f"bus only, not to interface {iface!r}")
    rate = config.get("bitrate")
    if rate is not None and (isinstance(rate, bool) or not isinstance(rate, (int, float))
                             or rate <= 0 or rate != int(rate)):
        raise BusOpenError(f"bitrate {rate!r} is not a positive whole number of bit/s "
                       f"(e.g. --bitrate 500000 or CAN_BITRATE=500000)")
    what = f"{iface} bus on channel {ch!r}" + (f" at {int(rate)} bit/s" if rate else "")
    try:
        return can.Bus(channel=ch, interface=iface, ignore_config=True, **config)
    except Exception as exc:
        raise BusOpenError(f"cannot open the {what}: {exc}; {_hint(iface, ch, exc)}") from exc


def bitrate_arg(text: str) -> int:
    """argparse type of a bitrate flag."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a bitrate: {text!r} (bit/s, e.g. 500000)") \
            from None
    if not value > 0 or not value.is_integer():
        raise argparse.ArgumentTypeError(f"bitrate must be a positive whole number, got {text!r}")
    return int(value)


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The bus flags shared by every subcommand that opens a bus."""
    g = parser.add_argument_group(
        "CAN bus", "python-can settings; unset ones come from CAN_INTERFACE / CAN_CHANNEL / "
                   "CAN_BITRATE / CAN_CONFIG or python-can's config file; default: the "
                   "embedded bus 'hilrig', channel rig0, 1 Mbit/s")
    g.add_argument("--interface", default=None, metavar="NAME",
                   help="python-can interface: hilrig (embedded, default), socketcan, pcan, ...")
    g.add_argument("--channel", default=None, help="e.g. rig0, vcan0, can0, PCAN_USBBUS1")
    g.add_argument("--bitrate", type=bitrate_arg, default=None, help="arbitration bitrate, bit/s")
    g.add_argument("--fd", action=argparse.BooleanOptionalAction, default=None,
                   help="CAN FD")
    g.add_argument("--data-bitrate", type=bitrate_arg, default=None,
                   help="CAN FD data-phase bitrate, bit/s")
    # not --timing: python-can's tools use that name for bit-timing parameters
    g.add_argument("--bus-timing", dest="timing", choices=("ideal", "bitrate"), default=None,
                   help="embedded bus: frames take their bit time (bitrate, default) or "
                        "arrive at once (ideal)")


def bus_kwargs_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The :func:`open_bus` arguments the flags of :func:`add_bus_arguments` set."""
    keys = ("interface", "channel", "bitrate", "fd", "data_bitrate", "timing")
    return {k: getattr(args, k) for k in keys if getattr(args, k, None) is not None}
