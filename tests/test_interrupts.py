"""A Ctrl-C whose KeyboardInterrupt Python drops (raised inside a ``__del__``) still stops the command.

Python prints "Exception ignored" for an exception raised where it cannot propagate, and goes on;
under load a Ctrl-C early in ``rig run`` once landed there, and the 30 s run went on to the end
(exit 0). The CLI's handler counts the signal too, and every part that installs its own handler
starts from that count.
"""

from __future__ import annotations

import gc
import signal
import sys

import pytest

from rig.realtime import interrupts
from rig.realtime.loops import StopFlag


@pytest.fixture
def cli_handler():
    previous = signal.signal(signal.SIGINT, interrupts.handler)
    interrupts.taken.clear()
    yield
    signal.signal(signal.SIGINT, previous)
    interrupts.taken.clear()


class _SignalledInDel:
    def __del__(self) -> None:
        signal.raise_signal(signal.SIGINT)  # the handler runs here: its KeyboardInterrupt is dropped


def _drop_a_ctrl_c() -> list[type]:
    """A Ctrl-C inside a ``__del__``; the exceptions Python dropped ("Exception ignored in")."""
    dropped: list[type] = []
    previous, sys.unraisablehook = sys.unraisablehook, lambda u: dropped.append(u.exc_type)
    try:
        obj = _SignalledInDel()
        del obj
        gc.collect()
    finally:
        sys.unraisablehook = previous
    return dropped


def test_the_dropped_keyboard_interrupt_is_counted(cli_handler):
    assert _drop_a_ctrl_c() == [KeyboardInterrupt]  # and none reached here: that is the case
    assert interrupts.taken == [signal.SIGINT] and interrupts.names() == ["SIGINT"]


def test_a_loop_installed_after_it_stops_at_once(cli_handler):
    _drop_a_ctrl_c()
    stop = StopFlag().install()
    assert stop.set and stop.reason == "SIGINT"


def test_without_a_ctrl_c_a_loop_runs(cli_handler):
    assert not StopFlag().install().set  # the check that can fail: nothing is set by itself


@pytest.mark.realtime
def test_rig_run_after_a_dropped_ctrl_c_stops_at_once(tmp_path, cli_handler, monkeypatch):
    from rig.realtime.conductor import Rig, RigSettings

    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(tmp_path / "rt"))
    _drop_a_ctrl_c()
    settings = RigSettings(device="hydraulic", law="bc-td", scenario="test2", duration_s=30.0, seed=0,
                           watchdog_ms=20, path=tmp_path / "run.mcap", bus_flags=())
    outcome = Rig(settings).run()
    assert "interrupted (Ctrl-C): stopped every process" in outcome.problems
    assert outcome.wall_s < 20.0  # not the 30 s run: stopped at its first check


def test_main_starts_and_ends_with_no_ctrl_c(cli_handler, tmp_path, capsys):
    from rig.cli.main import main

    interrupts.taken.append(signal.SIGINT)  # an earlier command's: not this one's
    assert main(["view", str(tmp_path / "none.mcap"), "--save", str(tmp_path / "x.rrd")]) != 0
    assert "interrupted" not in capsys.readouterr().err
    assert interrupts.taken == []
