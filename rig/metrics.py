"""Tracking indices of a run, from the controller's monitor series.

The papers' indices: IAPE = max |e|, IMSE = mean(e^2), IMSC = mean(u^2)
(servo valve paper, eqs. 31-33), and the RMS error; computed after the
scenario's start-up ``skip`` (model time).  Tracking errors are the monitor
keys starting with ``error``; control inputs the command signals.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np


def stack_rows(rows: list[Mapping[str, float]]) -> dict[str, np.ndarray]:
    """A list of per-tick dicts as one array per key (NaN where a row lacks the key)."""
    keys = rows[0].keys() if rows else ()
    return {key: np.array([r.get(key, np.nan) for r in rows], dtype=float) for key in keys}


def tracking_indices(t: np.ndarray, monitor: Mapping[str, np.ndarray],
                     commands: Mapping[str, np.ndarray], skip: float = 0.0,
                     inputs: tuple[str, ...] | None = None) -> dict[str, float]:
    """IAPE, IMSE, RMS per error series and IMSC per command signal, after ``skip``."""
    out: dict[str, float] = {}
    if t.size == 0:
        return out
    sel = t >= skip
    for key, series in monitor.items():
        if not key.startswith("error"):
            continue
        e = series[sel]
        e = e[np.isfinite(e)]
        if e.size == 0:
            continue
        suffix = key[len("error"):]
        out[f"IAPE{suffix}"] = float(np.max(np.abs(e)))
        out[f"IMSE{suffix}"] = float(np.mean(e * e))
        out[f"RMS{suffix}"] = float(np.sqrt(np.mean(e * e)))
    for key, series in commands.items():
        if inputs is not None and key not in inputs:
            continue
        u = series[sel]
        u = u[np.isfinite(u)]
        if u.size:
            out[f"IMSC_{key}"] = float(np.mean(u * u))
    return out
