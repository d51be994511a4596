"""The one parse of /proc/PID/stat that the CPU meter and the lock-holder report share."""

from __future__ import annotations

import os
import subprocess
import sys

from conftest import wait_for
from rig import procfs
from rig.bus.embedded import lockholder
from rig.realtime.cpu import cpu_seconds

NAME = "a) b (c"  # a command name may hold spaces and parentheses: it ends at the last ")"


def test_a_name_with_parentheses_and_spaces_and_the_fields_after_it():
    code = ("import ctypes, sys, time; ctypes.CDLL(None).prctl(15, sys.argv[1].encode(), 0, 0, 0); "
            "print(flush=True); time.sleep(30)")
    child = subprocess.Popen([sys.executable, "-c", code, NAME], stdout=subprocess.PIPE)
    try:
        child.stdout.readline()  # named
        comm, fields = procfs.stat(child.pid)
        assert comm == NAME and fields[0] in "SR" and int(fields[1]) == os.getpid()  # state, ppid
        assert lockholder.process(child.pid) == (NAME, fields[0])
        assert cpu_seconds(child.pid) is not None
    finally:
        child.kill()
        child.wait()
    wait_for(lambda: procfs.stat(child.pid) is None, "the reaped child gone from /proc", 10.0)
    assert lockholder.process(child.pid) == ("?", "?") and cpu_seconds(child.pid) is None
