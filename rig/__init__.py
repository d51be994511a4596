"""hilrig: a hardware-in-the-loop test rig over CAN."""

import os

if os.environ.get("HILRIG_NO_MF4"):  # before anything of the rig imports can: see rig.lean
    from rig.lean import keep_mf4_out
    keep_mf4_out()

from rig.version import __version__  # noqa: E402

__all__ = ["__version__"]


def __getattr__(name: str):
    # ``from rig import Rig``: the Python API (rig.api), imported on first use so that
    # ``import rig`` stays light for the real-time processes
    if name in ("Rig", "RunResult"):
        from rig import api
        return getattr(api, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
