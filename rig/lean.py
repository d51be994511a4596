"""Start-up of the rig's own processes without python-can's optional MF4 support.

A module of its own that imports nothing, so a process can call it before its first
``import can``.
"""

import sys

# the command that runs an embedded bus server as a process of its own, MF4 support kept out
SERVER_MAIN = ("from rig.lean import keep_mf4_out; keep_mf4_out(); import runpy; "
               "runpy.run_module('rig.bus.embedded.server', run_name='__main__', alter_sys=True)")


def keep_mf4_out() -> None:
    """Make ``import asammdf`` fail in this process, so python-can's can.io runs without MF4.

    can.io imports asammdf when it is installed: sympy and pandas, 0.7 s of start-up and
    ~200 MB that mlockall would lock in a real-time process.  Only ``rig export`` writes
    MF4; the rig's other processes (its CLI's subcommands, the live view, the auto-started
    bus server) call this first.  Code that merely imports the rig is left alone, unless
    the environment variable ``HILRIG_NO_MF4`` is set (``import rig`` then calls this).
    """
    sys.modules.setdefault("asammdf", None)
