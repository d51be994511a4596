"""Start-up deadlines that scale with the machine.

A part's start-up (Python imports, opening a bus, a first frame) takes longer on
a slow machine: in the QEMU guest of the SocketCAN tests about 15x the host's.
``HILRIG_TIMEOUT_SCALE`` (a number >= 1, default 1) multiplies every such
deadline, and the controller's bound on a sample's age (one period here: on a
slower machine a frame's trip from the kernel to the law takes that much
longer).  The control period and the device's watchdog do not scale.
"""

from __future__ import annotations

import math
import os

from rig.errors import ConfigError

ENV = "HILRIG_TIMEOUT_SCALE"


def scale() -> float:
    """The factor from ``HILRIG_TIMEOUT_SCALE``; a value that is not a finite number >= 1 is an error."""
    text = os.environ.get(ENV, "").strip()
    if not text:
        return 1.0
    try:
        value = float(text)
    except ValueError:
        raise ConfigError(f"{ENV}={text!r} is not a number (a factor >= 1, e.g. 20)") from None
    if not math.isfinite(value) or value < 1.0:
        raise ConfigError(f"{ENV}={text!r} must be a finite factor >= 1 (e.g. 20 on a slow machine)")
    return value


def scaled(seconds: float) -> float:
    """``seconds`` times the machine's factor: a start-up deadline for this machine."""
    return seconds * scale()
