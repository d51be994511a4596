"""Tracking indices of a run, from the controller's monitor series.

The papers' indices: IAPE = max |e|, IMSE = mean(e^2), IMSC = mean(u^2)
(servo valve paper, eqs. 31-33), and the RMS error; computed after the
scenario's start-up ``skip`` (model time).

Each device's law names its monitor values its own way; :data:`TRACKING`
says which are the reference and the tracking error (measured - reference)
per axis, so the rig, the viewer and the summary speak of ``reference``,
``measured`` and ``error`` for every device.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

# device -> ((axis suffix, reference key, error key), ...); errors are measured - reference
TRACKING: dict[str, tuple[tuple[str, str, str], ...]] = {
    "hydraulic": (("", "r", "e"),),                           # m
    "gyro": (("_x", "ref_x", "err_x"), ("_y", "ref_y", "err_y")),  # normalised (q0 = 1 um)
    "electrostatic": (("", "yd", "z1"),),                     # x1 = x / g0
}
# command signal -> factor to the paper's unit of IMSC (servo valve: +-1 = +-10 V, IMSC in V^2)
INPUT_SCALE: dict[str, dict[str, float]] = {"hydraulic": {"SpoolCmd": 10.0}}


def stack_rows(rows: list[Mapping[str, float]]) -> dict[str, np.ndarray]:
    """A list of per-tick dicts as one array per key (NaN where a row lacks the key)."""
    keys = rows[0].keys() if rows else ()
    return {key: np.array([r.get(key, np.nan) for r in rows], dtype=float) for key in keys}


def standard_tracking(device: str, values: Mapping[str, float]) -> dict[str, float]:
    """``reference``, ``measured``, ``error`` (per axis suffix) of one monitor row."""
    out: dict[str, float] = {}
    for axis, ref, err in TRACKING.get(device, ()):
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
    for axis, _ref, err in TRACKING.get(device, ()):
        if err not in monitor:
            continue
        e = monitor[err][sel]
        e = e[np.isfinite(e)]
        if e.size:
            out[f"IAPE{axis}"] = float(np.max(np.abs(e)))
            out[f"IMSE{axis}"] = float(np.mean(e * e))
            out[f"RMS{axis}"] = float(np.sqrt(np.mean(e * e)))
    scale = INPUT_SCALE.get(device, {})
    for key, series in commands.items():
        u = series[sel] * scale.get(key, 1.0)
        u = u[np.isfinite(u)]
        if u.size:
            out[f"IMSC_{key}"] = float(np.mean(u * u))
    return out
