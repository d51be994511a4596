"""``rig bench [NAME ...] [--short]``: run the benchmark scripts of a checkout and show their figures.

The scripts live in ``bench/`` of the source tree (not in the installed
package); each runs as its own process, one after the other, so that no two
benchmarks disturb each other's timing.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

from rig.errors import ConfigError

# the few scripts without a --short flag: the arguments that make them quick
SHORT_ARGS: dict[str, tuple[str, ...]] = {
    "codec": ("--number", "100", "--repeat", "10"),
    "recorder": ("--frames", "10000", "--seconds", "1", "--rounds", "2"),
    "soak": ("--seconds", "5"),
}


def bench_dir() -> Path:
    """``bench/`` of the checkout this package runs from (``HILRIG_BENCH_DIR`` overrides)."""
    env = os.environ.get("HILRIG_BENCH_DIR")
    path = Path(env) if env else Path(__file__).resolve().parents[2] / "bench"
    if not path.is_dir():
        raise ConfigError(f"benchmark scripts not found at {path}: they are in the source checkout "
                          f"(bench/), not in the installed package; run from a checkout or set "
                          f"HILRIG_BENCH_DIR")
    return path


def available(path: Path) -> list[str]:
    """Benchmark names: ``bench/bench_NAME.py``."""
    return sorted(p.stem[len("bench_"):] for p in path.glob("bench_*.py"))


def command(path: Path, name: str, short: bool) -> list[str]:
    args = (SHORT_ARGS.get(name, ("--short",)) if short else ())
    return [sys.executable, str(path / f"bench_{name}.py"), *args]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("bench", help="run the benchmarks (bench/*.py) and print their figures",
                       description="Run the named benchmark scripts (all by default) one after the "
                                   "other and print their figures, each beside the baseline it "
                                   "measured in the same run.")
    p.add_argument("names", nargs="*", metavar="NAME",
                   help="benchmarks to run, e.g. clock rig bus (default: all)")
    p.add_argument("--short", action="store_true", help="the quick variant of each (CI)")
    p.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    return p


def run(args: argparse.Namespace) -> int:
    path = bench_dir()
    names = available(path)
    if args.list:
        print("\n".join(names))
        return 0
    unknown = [n for n in args.names if n not in names]
    if unknown:
        raise ConfigError(f"unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(names)}")
    env = dict(os.environ)
    root = str(path.parent)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [root, env.get("PYTHONPATH")]))
    failed: list[str] = []
    for name in args.names or names:
        argv = command(path, name, args.short)
        print(f"=== {name}: {' '.join(argv[1:])} ({time.strftime('%H:%M:%S')}, "
              f"load {os.getloadavg()[0]:.2f})", flush=True)
        code = subprocess.call(argv, env=env, cwd=root)
        if code != 0:
            failed.append(f"{name} (exit {code})")
            print(f"=== {name} failed with exit code {code}", flush=True)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0
