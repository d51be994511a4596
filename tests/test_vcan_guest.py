"""The vcan group (tests/vcan, the socketcan tests of test_bus_open) run from the host in the QEMU guest.

.ci/vcan/run-group.sh boots the guest of .ci/vcan/run-in-guest.sh (a real Linux
vcan0), runs ``pytest -m vcan`` there and prints "vcan group: <pytest's line>".
Setup needs root once (apt-get install qemu-system-x86 can-utils; Debian's kernel
.deb); without it, or without qemu, this skips and says why.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess

import pytest

from conftest import ROOT

GROUP = ROOT / ".ci" / "vcan" / "run-group.sh"
GUEST_LIMIT_S = 15 * 60  # the group's budget here; the runner kills the guest a little later

# the guest runs the rig's processes on its wall clock (15x slower than this host): realtime too
pytestmark = [pytest.mark.vcan, pytest.mark.slow, pytest.mark.realtime]


def _setup_problem() -> str | None:
    if os.environ.get("HILRIG_IN_VCAN_GUEST"):
        return "already inside the vcan guest"
    if shutil.which("qemu-system-x86_64") is None and os.geteuid() != 0:
        return "qemu-system-x86_64 missing and not root (apt-get install qemu-system-x86 can-utils)"
    setup = subprocess.run([str(ROOT / ".ci" / "vcan" / "run-in-guest.sh"), "--setup"],
                           capture_output=True, text=True, timeout=900)
    if setup.returncode != 0:
        return f"the vcan guest cannot be set up: {setup.stderr.strip().splitlines()[-1:]}"
    return None


@pytest.mark.timeout(GUEST_LIMIT_S + 600)
def test_the_vcan_group_passes_in_the_guest():
    problem = _setup_problem()
    if problem:
        pytest.skip(problem)
    proc = subprocess.run([str(GROUP)], capture_output=True, text=True, cwd=ROOT,
                          timeout=GUEST_LIMIT_S + 300)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("vcan group: ")), None)
    print(proc.stdout[-4000:])
    assert line is not None, f"no group line (exit {proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    assert proc.returncode == 0, f"{line}\n{proc.stdout[-6000:]}"
    # an xfailed test (its reason in tests/vcan) is no failure: "1 xfailed" holds no word "failed"
    assert re.search(r"\b\d+ passed\b", line) and not re.search(r"\b(failed|errors?)\b", line), line
