"""The controller's recovery policy (``--recover-after N``) and its running indices, in process.

Device firmware and controller node exchange frames tick by tick (no bus, no clock):
40 lost commands trip the 20 ms watchdog; the board latches fail-safe and stays so
unless the policy sends ResetFault after N healthy periods.
"""

from __future__ import annotations

import numpy as np
import pytest

from rig.nodes.device import DeviceFirmware, FirmwareConfig
from rig import registry
from rig.nodes.controller import ControllerConfig, ControllerNode
from rig.errors import ConfigError
from rig.metrics import RunningIndices, tracking_indices


def exchange(recover_after: int | None, ticks: int = 3000, lost: range = range(1000, 1040)):
    law, scenario = registry.resolve("hydraulic", None, None)
    fw = DeviceFirmware(registry.make_device("hydraulic", scenario, seed=0),
                        FirmwareConfig(watchdog_ticks=20))
    node = ControllerNode("hydraulic", registry.make_controller("hydraulic", law, scenario),
                          ControllerConfig(recover_after=recover_after))
    pending = node.start()
    fail_safe_seen = False
    for tick in range(ticks):
        for m in pending:
            fw.on_message(m)
        pending = []
        for m in fw.tick():
            pending += node.on_message(m, now=tick * 1e-3)
        if tick in lost:
            pending = []  # the commands of these ticks never arrive
        fail_safe_seen |= fw.fail_safe
    return fw, node, fail_safe_seen


def test_without_the_policy_a_tripped_board_stays_fail_safe():
    fw, node, seen = exchange(None)
    assert fw.counters.watchdog_trips == 1 and seen
    assert fw.fail_safe and node.counters.fault_resets == 0


def test_recover_after_sends_reset_fault_and_the_board_runs_again():
    fw, node, seen = exchange(50)
    assert fw.counters.watchdog_trips == 1 and seen
    assert not fw.fail_safe and fw.enabled
    assert node.counters.fault_resets >= 1
    assert any("ResetFault" in text for _t, text in node.events)


def test_recover_after_out_of_range_is_refused():
    with pytest.raises(ConfigError, match="recover_after"):
        ControllerConfig(recover_after=0)


def test_running_indices_match_the_batch_ones():
    rng = np.random.default_rng(1)
    n, dt, skip = 5000, 0.001, 1.0
    e = rng.normal(0, 1e-3, n)
    u = rng.normal(0, 0.3, n)
    e[3000] = np.nan  # a non-finite sample is left out by both
    acc = RunningIndices("hydraulic", dt, skip)
    for k in range(n):
        acc.add(k, {"e": float(e[k]), "r": 0.05}, {"SpoolCmd": float(u[k])})
    got, used = acc.result()
    want = tracking_indices("hydraulic", np.arange(n) * dt, {"e": e}, {"SpoolCmd": u}, skip=skip)
    assert used == skip and got.keys() == want.keys()
    for key in want:
        assert got[key] == pytest.approx(want[key], rel=1e-9)
    assert len(acc._early_t) == int(skip / dt)  # only the start-up transient is kept


def test_running_indices_of_a_run_within_the_skip_use_its_second_half():
    acc = RunningIndices("hydraulic", 0.001, 1.0)
    for k in range(400):
        acc.add(k, {"e": 1.0 if k < 200 else 2.0, "r": 0.0}, {"SpoolCmd": 0.1})
    got, used = acc.result()
    assert used == pytest.approx(0.1995)
    assert got["IAPE"] == 2.0 and got["IMSE"] == pytest.approx(4.0, rel=0.02)
