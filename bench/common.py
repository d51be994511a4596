"""Shared helpers of the bench scripts: interleaved rounds, medians, percentile rows, load, CPU.

This VM's noise drifts from minute to minute, so every benchmark runs its
contestants in several short rounds, rotating the order each round, and
compares medians of the rounds (never runs made at different times).
"""

from __future__ import annotations

import os
import statistics
import sys
from pathlib import Path
from typing import Iterable, Mapping, Sequence, TypeVar

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

from rig.metrics import percentiles_us  # noqa: E402
from rig.realtime.cpu import cpu_seconds  # noqa: E402,F401  (bench_rig samples with it)

T = TypeVar("T")
LATE_QS = (50.0, 99.0, 99.9, 100.0)
LATE_KEYS = ("p50", "p99", "p99.9", "max")


def rotated(items: Sequence[T], round_index: int) -> list[T]:
    """``items`` rotated by the round index, so no contestant always runs first."""
    k = round_index % len(items) if items else 0
    return list(items[k:]) + list(items[:k])


def late_row(late_us: np.ndarray, period_us: float = 1000.0) -> dict[str, float]:
    """p50/p99/p99.9/max of lateness (us) and misses (ticks a whole period or more late)."""
    row = dict(zip(LATE_KEYS, percentiles_us(np.asarray(late_us, dtype=float), LATE_QS)))
    row["misses"] = float(np.count_nonzero(np.asarray(late_us) >= period_us))
    row["n"] = float(np.size(late_us))
    return row


def medians(rounds: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Per key, the median over rounds (keys missing or NaN in a round are skipped there)."""
    rounds = list(rounds)
    keys = {k for r in rounds for k in r}
    out: dict[str, float] = {}
    for key in sorted(keys):
        vals = [float(r[key]) for r in rounds if key in r and r[key] == r[key]]
        out[key] = statistics.median(vals) if vals else float("nan")
    return out


def median_ratio(num: Sequence[Mapping[str, float]], den: Sequence[Mapping[str, float]],
                 key: str) -> float:
    """Median of the per-round ratios ``num[i][key] / den[i][key]`` (rounds paired in time)."""
    ratios = [a[key] / b[key] for a, b in zip(num, den) if b.get(key) and a.get(key) == a.get(key)]
    return statistics.median(ratios) if ratios else float("nan")


def fmt(value: float, digits: int = 1) -> str:
    if value != value:
        return "-"
    return f"{value:.{digits}f}" if abs(value) < 1e5 else f"{value:.3g}"


def table(headers: Sequence[str], rows: Sequence[Sequence[object]], first_width: int = 34) -> str:
    """A fixed-width text table: the first column left-aligned, the rest right-aligned."""
    widths = [first_width] + [max(9, len(h) + 2) for h in headers[1:]]
    lines = ["".join(h.ljust(w) if i == 0 else h.rjust(w) for i, (h, w) in enumerate(zip(headers, widths)))]
    lines.append("-" * sum(widths))
    for row in rows:
        lines.append("".join(str(c).ljust(w) if i == 0 else str(c).rjust(w)
                             for i, (c, w) in enumerate(zip(row, widths))))
    return "\n".join(lines)


def load_text() -> str:
    """The machine's load average now (the context every figure needs on a shared VM)."""
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} CPUs"


_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def steal_seconds() -> float:
    """CPU time the hypervisor took from this VM so far, all CPUs (/proc/stat ``steal``; 0 if absent)."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
    except OSError:
        return 0.0
    return int(fields[8]) / _CLK_TCK if len(fields) > 8 else 0.0
