"""A run's figures: tracking indices from the controller's monitor series, and per-tick timing samples.

The papers' indices: IAPE = max |e|, IMSE = mean(e^2), IMSC = mean(u^2)
(servo valve paper, eqs. 31-33), and the RMS error; computed after the
scenario's start-up ``skip`` (model time).

Each device's law names its monitor values its own way; :class:`rig.devices.DeviceSpec`'s ``tracking``
says which are the reference and the tracking error (measured - reference)
per axis, so the rig, the viewer and the summary speak of ``reference``,
``measured`` and ``error`` for every device.
"""

from __future__ import annotations

import math
import operator
from typing import Mapping

import numpy as np

from rig import devices
from rig.errors import ConfigError

def tracking(device: str) -> tuple[tuple[str, str, str], ...]:
    """((axis suffix, reference key, error key), ...) of ``device``'s spec; errors are measured - reference."""
    try:
        spec = devices.get(device)
    except ConfigError:  # a recording of a device this installation does not know: no indices
        return ()
    return tuple((a.suffix, a.reference, a.error) for a in spec.tracking)


def input_scale(device: str) -> Mapping[str, float]:
    """Command signal -> factor to the paper's unit of IMSC (servo valve: +-1 = +-10 V, IMSC in V^2)."""
    try:
        return devices.get(device).input_scale
    except ConfigError:
        return {}


def stack_rows(rows: list[Mapping[str, float]]) -> dict[str, np.ndarray]:
    """A list of per-tick dicts as one array per key (NaN where a row lacks the key)."""
    keys = tuple(rows[0].keys()) if rows else ()
    if len(keys) > 1:
        try:  # the usual case, every row with the first row's keys: one C-level call per row
            table = np.array(list(map(operator.itemgetter(*keys), rows)), dtype=float)
        except KeyError:
            pass
        else:
            return {key: table[:, i].copy() for i, key in enumerate(keys)}
    return {key: np.array([r.get(key, np.nan) for r in rows], dtype=float) for key in keys}


def standard_tracking(device: str, values: Mapping[str, float]) -> dict[str, float]:
    """``reference``, ``measured``, ``error`` (per axis suffix) of one monitor row."""
    out: dict[str, float] = {}
    for axis, ref, err in tracking(device):
        if ref in values and err in values:
            out[f"reference{axis}"] = values[ref]
            out[f"error{axis}"] = values[err]
            out[f"measured{axis}"] = values[ref] + values[err]
    return out


def tracking_indices(device: str, t: np.ndarray, monitor: Mapping[str, np.ndarray],
                     commands: Mapping[str, np.ndarray], skip: float = 0.0) -> dict[str, float]:
    """IAPE, IMSE, RMS per axis and IMSC per command signal, after ``skip``."""
    out: dict[str, float] = {}
    if t.size == 0:
        return out
    sel = t >= skip
    for axis, _ref, err in tracking(device):
        if err not in monitor:
            continue
        e = monitor[err][sel]
        e = e[np.isfinite(e)]
        if e.size:
            out[f"IAPE{axis}"] = float(np.max(np.abs(e)))
            out[f"IMSE{axis}"] = float(np.mean(e * e))
            out[f"RMS{axis}"] = float(np.sqrt(np.mean(e * e)))
    scale = input_scale(device)
    for key, series in commands.items():
        u = series[sel] * scale.get(key, 1.0)
        u = u[np.isfinite(u)]
        if u.size:
            out[f"IMSC_{key}"] = float(np.mean(u * u))
    return out


class RunningIndices:
    """:func:`tracking_indices` of a run as it goes, in memory that does not grow with it.

    After ``skip`` (model time) only running maxima and sums are kept.  The
    samples before ``skip`` are kept (at most ``skip / dt`` rows), so a run that
    ends within the start-up transient is indexed over its second half, as
    :meth:`result` says.
    """

    def __init__(self, device: str, dt: float, skip: float) -> None:
        self.device, self.dt, self.skip = device, dt, skip
        self._axes = tracking(device)
        self._scale = input_scale(device)
        self._early_t: list[float] = []
        self._early_monitor: list[dict[str, float]] = []
        self._early_commands: list[dict[str, float]] = []
        self._err: dict[str, list[float]] = {}   # axis -> [max |e|, sum e^2, n]
        self._cmd: dict[str, list[float]] = {}   # command key -> [sum u^2, n]
        self.last_t: float | None = None

    def add(self, k: int, monitor: Mapping[str, float], commands: Mapping[str, float]) -> None:
        t = k * self.dt
        self.last_t = t
        if t < self.skip:
            self._early_t.append(t)
            self._early_monitor.append({err: monitor[err] for _a, _r, err in self._axes if err in monitor})
            self._early_commands.append(dict(commands))
            return
        for axis, _ref, err in self._axes:
            e = monitor.get(err)
            if e is not None and math.isfinite(e):
                acc = self._err.setdefault(axis, [0.0, 0.0, 0])
                acc[0] = max(acc[0], abs(e))
                acc[1] += e * e
                acc[2] += 1
        for key, value in commands.items():
            u = value * self._scale.get(key, 1.0)
            if math.isfinite(u):
                acc = self._cmd.setdefault(key, [0.0, 0])
                acc[0] += u * u
                acc[1] += 1

    def result(self) -> tuple[dict[str, float], float]:
        """The indices and the skip they used (half the run when it ended within ``skip``)."""
        if self.last_t is not None and self.skip >= self.last_t:
            skip = self.last_t / 2
            return tracking_indices(self.device, np.array(self._early_t), stack_rows(self._early_monitor),
                                    stack_rows(self._early_commands), skip=skip), skip
        out: dict[str, float] = {}
        for axis, (peak, sq, n) in self._err.items():
            out[f"IAPE{axis}"] = peak
            out[f"IMSE{axis}"] = sq / n
            out[f"RMS{axis}"] = math.sqrt(sq / n)
        for key, (sq, n) in self._cmd.items():
            out[f"IMSC_{key}"] = sq / n
        return out, self.skip


class StatsRing:
    """A bounded record of per-tick samples (ns), so a long run does not grow memory."""

    def __init__(self, capacity: int = 1 << 20) -> None:
        self._buf = np.zeros(capacity, dtype=np.int64)
        self._n = 0

    def add(self, value_ns: int) -> None:
        self._buf[self._n % len(self._buf)] = value_ns
        self._n += 1

    def extend(self, values_ns: np.ndarray) -> None:
        """Add samples in order (the ring keeps the last ``capacity`` of all it was given)."""
        total = len(values_ns)
        if not total:
            return
        cap = len(self._buf)
        keep = values_ns[-cap:]
        at = (self._n + total - len(keep)) % cap
        first = min(len(keep), cap - at)
        self._buf[at:at + first] = keep[:first]
        self._buf[:len(keep) - first] = keep[first:]
        self._n += total

    def __len__(self) -> int:
        return self._n

    def values_ns(self) -> np.ndarray:
        return self._buf[: min(self._n, len(self._buf))]

    def values_us(self) -> np.ndarray:
        return self.values_ns() / 1000.0


def percentiles_us(values_us: np.ndarray, qs: tuple[float, ...]) -> list[float]:
    if values_us.size == 0:
        return [float("nan")] * len(qs)
    return [float(v) for v in np.percentile(values_us, qs)]
