"""The layers hold: import-linter's contracts ([tool.importlinter] in pyproject.toml)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import PACKAGES

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_are_kept():
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    if not Path(exe).exists():
        pytest.fail("lint-imports is missing: pip install -e '.[test]' installs import-linter")
    out = subprocess.run([exe, "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-6000:] + out.stderr[-2000:]
    assert "0 broken" in out.stdout


def _lint(root: Path) -> subprocess.CompletedProcess:
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run([exe, "--no-cache"], cwd=root, capture_output=True, text=True, timeout=300, env=env)


@pytest.mark.parametrize("module, line, contract", [
    ("rig/protocol/codec.py", "import rig.sim.lockstep", "the rig's layers"),
    ("firmware_sim/hydraulic/board.py", "import rig.protocol", "boards know the shared vocabulary"),
    ("controllers/hydraulic/laws.py", "import rig.errors", "controllers are laws"),
])
def test_a_wrong_import_breaks_a_contract(tmp_path, module, line, contract):
    # the contracts can fail: the same tree with one upward import added
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.so"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    target = tmp_path / module
    target.write_text(target.read_text() + f"\n{line}  # noqa\n")
    out = _lint(tmp_path)
    assert out.returncode != 0, out.stdout[-3000:]
    assert f"{contract}" in out.stdout and "BROKEN" in out.stdout, out.stdout[-3000:]
