"""Lockstep speed of every device with no C extension imported: the Python twins' baseline.

``python bench/lockstep_python_only.py --ticks N`` prints one JSON line, device -> CPU us per
1 ms tick.  Every extension pyproject.toml builds is marked unimportable before the rig is
imported, so each module's Python fallback runs (what a machine without a compiler runs).
bench_campaign.py runs it as a child in every round of its lockstep table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def extension_modules() -> list[str]:
    """The C extensions pyproject.toml builds (each optional, each with a Python twin)."""
    with open(ROOT / "pyproject.toml", "rb") as f:
        return [e["name"] for e in tomllib.load(f)["tool"]["setuptools"]["ext-modules"]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=5000)
    args = ap.parse_args()
    for name in extension_modules():
        sys.modules[name] = None  # type: ignore[assignment]  # its import fails: the fallback runs
    sys.path.insert(0, str(ROOT))
    from rig import registry
    from rig.sim.lockstep import run_lockstep
    out = {}
    for dev in registry.DEVICES:
        run_lockstep(dev, ticks=200)  # imports, compiled protocols, caches
        t0 = time.process_time()
        run_lockstep(dev, ticks=args.ticks)
        out[dev] = (time.process_time() - t0) / args.ticks * 1e6
    print(json.dumps(out))


if __name__ == "__main__":
    main()
