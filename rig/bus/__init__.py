"""The CAN bus: opening any python-can bus, the embedded bus, frame lengths.

``open_bus`` opens python-can's interfaces (socketcan, pcan, ...) or the
embedded bus ``hilrig`` (the default); ``stats(channel)`` reads the embedded
bus's counters and load from any process.
"""

from rig.bus.open import EMBEDDED, add_bus_arguments, bus_kwargs_from_args, open_bus

__all__ = ["EMBEDDED", "add_bus_arguments", "bus_kwargs_from_args", "open_bus", "stats"]


def stats(channel: str = "rig0") -> dict:
    """Counters and load of the embedded bus on ``channel`` (see ``client.stats``)."""
    from rig.bus.embedded.client import stats as _stats
    return _stats(channel)
