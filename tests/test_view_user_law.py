"""``rig view`` of a run made with a user's own law, where its module is on the path and where it is not.

The view rebuilds the law's internals offline when it can make the law, and shows the recorded frames
without them when it cannot; a user's law has no barrier bounds to draw (only the electrostatic
board's own laws have one), and the view never makes a user's law just to look for one.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from rig.viewing.view import error_bounds

ROOT = Path(__file__).resolve().parents[1]
LAW = '''
class Hold:
    """Leaves both electrodes at the command's defaults; monitors the gap."""
    devices = ("electrostatic",)
    dt = 1e-3

    def __init__(self, scenario=None):
        self.reset()

    def reset(self):
        self._m = {}

    def step(self, sensors, k):
        self._m = {"gap": sensors["Gap"]}
        return {}

    def monitor(self):
        return dict(self._m)
'''


def test_barrier_bounds_only_for_the_boards_own_laws() -> None:
    lo, hi = error_bounds("electrostatic", "blf-of", None)[""]
    assert lo < 0 < hi
    assert error_bounds("electrostatic", None, None) == error_bounds("electrostatic", "blf-of", None)
    # neither imported nor made: a module that is not there, a label of a law given as an object
    assert error_bounds("electrostatic", "nosuch_module:Law", None) == {}
    assert error_bounds("electrostatic", "MyLaw", None) == {}
    assert error_bounds("hydraulic", "bc-td", None) == {}


@pytest.mark.realtime
def test_rig_view_of_a_run_with_a_users_law(tmp_path: Path) -> None:
    mod = tmp_path / "mod"
    mod.mkdir()
    (mod / "userlaw.py").write_text(LAW)
    env = dict(os.environ, HILRIG_RUNTIME_DIR=str(tmp_path / "rt"))
    with_law = dict(env, PYTHONPATH=os.pathsep.join((str(mod), str(ROOT))))
    rig = [sys.executable, "-m", "rig.cli.main"]
    # the view is the subject, not the watchdog: in a CI run with every worker busy the
    # controller was held up often enough that the 20 ms default tripped (once in five suite runs)
    run = subprocess.run([*rig, "run", "electrostatic", "--controller", "userlaw:Hold", "--duration", "1",
                          "--watchdog-ms", "500", "--out", str(tmp_path)], env=with_law,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    (mcap,) = tmp_path.glob("*.mcap")
    # its module on the path: the law rebuilt offline, the commands it gives are the recorded ones
    seen = subprocess.run([*rig, "view", str(mcap), "--save", str(tmp_path / "a.rrd")], env=with_law,
                          capture_output=True, text=True, timeout=120)
    assert seen.returncode == 0, seen.stdout + seen.stderr
    assert "userlaw:Hold rebuilt with the law's default gains; commands bit-identical" in seen.stdout
    # elsewhere (another machine, no module): the recording still opens, without the internals
    bare = dict(env, PYTHONPATH=str(ROOT))
    seen = subprocess.run([*rig, "view", str(mcap), "--save", str(tmp_path / "b.rrd")], env=bare,
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert seen.returncode == 0, seen.stdout + seen.stderr
    assert "the controller's internals are not shown: controller 'userlaw:Hold': cannot import" in seen.stdout
    assert (tmp_path / "b.rrd").stat().st_size > 10_000
