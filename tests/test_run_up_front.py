"""``rig run`` refuses, before any process starts, what cannot work: a missing --out folder tree,
python-can's in-process ``virtual`` interface, an unknown interface (said once)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from conftest import rig_cli


def rig_run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return rig_cli("run", "hydraulic", "--duration", "1", *args, cwd=cwd)


def test_an_out_folder_whose_parent_is_missing_is_an_error(tmp_path):
    done = rig_run("--out", str(tmp_path / "no" / "such"), cwd=tmp_path)
    assert done.returncode == 2 and "no folder" in done.stderr
    assert not (tmp_path / "no").exists()  # nothing was made


@pytest.mark.parametrize("interface, says", [
    ("virtual", "lives inside one process"),
    ("nosuch", "unknown CAN interface 'nosuch'"),
])
def test_an_interface_the_processes_cannot_share_is_refused_once(tmp_path, interface, says):
    done = rig_run("--interface", interface, "--out", str(tmp_path), cwd=tmp_path)
    assert done.returncode == 2
    assert done.stderr.count(says) == 1 and "problem:" not in done.stdout + done.stderr
    assert not list(tmp_path.glob("*.mcap"))  # refused before the recorder started
