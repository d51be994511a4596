"""MCAP topic names of a recording."""

from __future__ import annotations

RAW_TOPIC = "/can/raw"          # every frame seen, hilrig.CanFrame
EVENTS_TOPIC = "/rig/events"    # hilrig.RigEvent
TIMING_TOPIC = "/rig/timing"    # hilrig.TimingStats
SIGNALS_PREFIX = "/can/"        # decoded: /can/<device>/<Message>


def signal_topic(device: str, message: str) -> str:
    """The topic of one DBC message's decoded signals."""
    return f"{SIGNALS_PREFIX}{device}/{message}"


def split_signal_topic(topic: str) -> tuple[str, str] | None:
    """``(device, message)`` of a decoded-signal topic, else ``None``."""
    if not topic.startswith(SIGNALS_PREFIX) or topic == RAW_TOPIC:
        return None
    parts = topic[len(SIGNALS_PREFIX):].split("/")
    return (parts[0], parts[1]) if len(parts) == 2 else None
