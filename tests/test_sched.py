"""Real-time settings: what is asked for is granted or reported, and released."""

from __future__ import annotations

import os
import struct

import pytest

from rig.realtime import sched as realtime
from rig.realtime.sched import apply_realtime, release_realtime


def _pm_qos_now() -> int:
    """The system's current CPU latency target, us (the device reads back the aggregate)."""
    fd = os.open(realtime.PM_QOS_DEVICE, os.O_RDONLY)
    try:
        return struct.unpack("=i", os.read(fd, 4))[0]
    finally:
        os.close(fd)


def _pm_qos_usable() -> bool:
    return os.access(realtime.PM_QOS_DEVICE, os.R_OK | os.W_OK)


@pytest.mark.skipif(not _pm_qos_usable(),
                    reason=f"{realtime.PM_QOS_DEVICE} missing or not writable (needs root)")
@pytest.mark.parametrize("target", [0, 7])
def test_cpu_latency_target_is_held_until_released(target: int) -> None:
    before = _pm_qos_now()
    if before <= target:
        pytest.skip(f"another process already holds a target of {before} us")
    report = apply_realtime(priority=None, lock_memory=False, freeze_gc=False,
                            cpu_latency_us=target)
    try:
        assert report.cpu_latency_us == target
        assert f"CPU latency target {target} us" in report.summary()
        assert _pm_qos_now() == target
    finally:
        release_realtime(report)
    assert _pm_qos_now() == before and report.cpu_latency_us is None


def test_cpu_latency_target_not_asked_for_is_not_taken() -> None:
    report = apply_realtime(priority=None, lock_memory=False, freeze_gc=False)
    assert report.cpu_latency_us is None and report._pm_qos_fd == -1
    assert "latency" not in report.summary()


def test_cpu_latency_target_refused_is_reported_not_raised(monkeypatch, tmp_path) -> None:
    monkeypatch.setattr(realtime, "PM_QOS_DEVICE", str(tmp_path / "no-such-device"))
    report = apply_realtime(priority=None, lock_memory=False, freeze_gc=False, cpu_latency_us=0)
    assert report.cpu_latency_us is None
    assert "CPU latency target not permitted" in report.summary()


def test_negative_cpu_latency_is_an_error() -> None:
    with pytest.raises(ValueError, match="-1"):
        apply_realtime(priority=None, lock_memory=False, freeze_gc=False, cpu_latency_us=-1)


@pytest.mark.parametrize("command", [["device", "hydraulic"], ["control", "hydraulic"],
                                     ["run", "hydraulic", "--duration", "0.1"],
                                     ["bus", "serve", "--bus-timing", "ideal"], ["bus", "serve"]])
def test_cli_refuses_a_negative_cpu_latency(command: list[str], tmp_path, capsys,
                                            monkeypatch) -> None:
    from rig.cli.main import main

    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(tmp_path / "rt"))  # a private bus, if any

    code = main([*command, "--cpu-latency", "-5", "--channel", "rt-neg",
                 *(["--out", str(tmp_path)] if command[0] == "run" else [])])
    assert code != 0
    assert "error: --cpu-latency must be >= 0 us, got -5" in capsys.readouterr().err
    from rig.bus.embedded import wire
    assert not wire.socket_path("rt-neg").exists()  # refused before any bus was opened


_ARRAY_VMA = """
import re, sys
import numpy as np
from rig.realtime.sched import apply_realtime
if sys.argv[1] == "realtime":
    print(apply_realtime(priority=None, freeze_gc=False).summary())
a = np.ones(1 << 22)  # 32 MB: numpy asks for huge pages for it (madvise)
at = a.ctypes.data + a.nbytes // 2  # numpy advises the aligned part: the VMA splits at its start
for vma in re.split(r"^(?=[0-9a-f]+-[0-9a-f]+ )", open("/proc/self/smaps").read(), flags=re.M)[1:]:
    lo, hi = (int(x, 16) for x in vma.split(" ", 1)[0].split("-"))
    if lo <= at < hi:
        print(re.search(r"^THPeligible:.*$", vma, re.M).group())
"""


def _thp_eligible(mode: str) -> list[str]:
    """The script's lines: the real-time summary (``realtime`` only), then the array's THPeligible."""
    import subprocess
    import sys
    proc = subprocess.run([sys.executable, "-c", _ARRAY_VMA, mode], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.splitlines()


def _thp_mode() -> str:
    try:
        text = open("/sys/kernel/mm/transparent_hugepage/enabled").read()
    except OSError:
        return "absent"
    return text.split("[", 1)[1].split("]", 1)[0]


@pytest.mark.skipif(_thp_mode() in ("absent", "never"), reason="no transparent huge pages on this kernel")
def test_a_realtime_process_gives_khugepaged_nothing_to_collapse() -> None:
    """A locked real-time process asks for no transparent huge pages: khugepaged, collapsing its
    pages, would hold a page-table lock a loop woken on that CPU waits out (0.3-1 ms here).

    In a process of its own: apply_realtime locks the memory of the process it runs in."""
    summary, eligible = _thp_eligible("realtime")
    assert "no transparent huge pages" in summary
    assert eligible.split() == ["THPeligible:", "0"]


@pytest.mark.skipif(_thp_mode() in ("absent", "never"), reason="no transparent huge pages on this kernel")
def test_without_the_realtime_settings_numpys_big_array_is_a_huge_page_candidate() -> None:
    """The must-fail twin: the same array in a process that did not ask is eligible."""
    assert _thp_eligible("plain")[-1].split() == ["THPeligible:", "1"]
