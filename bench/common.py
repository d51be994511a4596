"""Shared helpers of the bench scripts: interleaved rounds, medians, percentile rows, load, CPU,
the per-part timer.

This VM's noise drifts from minute to minute, so every benchmark runs its
contestants in several short rounds, rotating the order each round, and
compares medians of the rounds (never runs made at different times).
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence, TypeVar

import numpy as np

# run from a checkout: this one, or the one $HILRIG_BENCH_CODE names (bench_tick --compare runs its
# own script on another checkout's code); before anything of the rig is imported
CODE_ENV = "HILRIG_BENCH_CODE"
sys.path.insert(0, os.environ.get(CODE_ENV) or str(Path(__file__).resolve().parents[1]))

from rig.lean import keep_mf4_out  # noqa: E402

# A bench script run as a program (and its spawned children, which carry its argv) starts as the
# rig's own processes do (rig.lean); a test that imports one for its functions keeps its MF4.
if Path(sys.argv[0]).resolve().parent == Path(__file__).resolve().parent:
    keep_mf4_out()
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


def _noop(*_args: object) -> None:
    return None


class PartTimer:
    """Exclusive time per part, from wrappers put on the parts' entry points for a measured run.

    A wrapped call's time less the wrapped calls made inside it is its part's.  A wrapper
    costs its caller ``overhead`` ns (:meth:`calibrate`); :meth:`exclusive` takes that off the
    caller's part and :meth:`loop_ns` off the unwrapped rest.
    """

    def __init__(self, parts: Sequence[str]) -> None:
        self.parts = tuple(parts)
        self.overhead = 0.0
        self.ns = dict.fromkeys(self.parts, 0)        # in place: the wrappers hold these dicts
        self.children = dict.fromkeys(self.parts, 0)  # wrapped calls made inside this part's calls
        self.top = 0                                  # wrapped calls made by the unwrapped rest
        self._stack: list[list[int]] = []             # per open call: [children's ns, children]

    def clear(self) -> None:
        for part in self.parts:
            self.ns[part] = self.children[part] = 0
        self.top = 0

    def wrap(self, part: str, f: Callable) -> Callable:
        clock, stack, ns, children = time.perf_counter_ns, self._stack, self.ns, self.children

        def timed(*args, **kwargs):
            frame = [0, 0]
            stack.append(frame)
            t0 = clock()
            try:
                return f(*args, **kwargs)
            finally:
                dt = clock() - t0
                stack.pop()
                ns[part] += dt - frame[0]
                children[part] += frame[1]
                if stack:
                    stack[-1][0] += dt
                    stack[-1][1] += 1
                else:
                    self.top += 1
        return timed

    def calibrate(self, n: int = 5_000) -> None:
        """The wrapper's cost to its caller: a wrapped no-op's time less a bare one's, less the
        no-op's own timed span (a wrapped call's span is taken off its caller already).

        Called with one argument, as most wrapped calls are; the least of a few tries, since
        noise only adds.
        """
        part = self.parts[0]
        wrapped, clock, tries = self.wrap(part, _noop), time.perf_counter_ns, []
        for _ in range(9):
            self.ns[part] = 0
            t0 = clock()
            for _ in range(n):
                _noop(n)
            t1 = clock()
            for _ in range(n):
                wrapped(n)
            tries.append(((clock() - t1) - (t1 - t0) - self.ns[part]) / n)
        self.overhead = max(0.0, min(tries))
        self.clear()

    def exclusive(self) -> dict[str, float]:
        """ns per part so far, each less the wrappers its calls made."""
        return {p: self.ns[p] - self.children[p] * self.overhead for p in self.parts}

    def loop_ns(self, total_ns: float) -> float:
        """What no wrapper covers of ``total_ns``, less the wrappers the rest itself called."""
        return total_ns - sum(self.ns.values()) - self.top * self.overhead
