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
