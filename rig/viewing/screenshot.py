"""Screenshots of ``.rrd`` files in the real Rerun viewer, drawn in software (Xvfb + lavapipe).

:func:`render` runs ``rerun --renderer vulkan --window-size WxH --screenshot-to PNG``
under ``xvfb-run``; :func:`view_regions` says where each view of a blueprint's
shown tab lands in that window, so a test can look at each one;
:func:`blank_views` names the views whose plot area is all background.
"""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np

from rig.errors import RecordingError

SIZE = (1600, 1000)  # logical pixels of the viewer window
# where the viewport sits in the window (logical px): below the menu and tab bars, above the
# collapsed time panel, measured on the 0.46 viewer at SIZE
VIEWPORT_TOP, VIEWPORT_BOTTOM = 67, 27
_TITLE, _LEFT_AXIS, _BOTTOM_AXIS, _MARGIN = 30, 45, 22, 8  # a view's chrome around its content


def missing() -> str | None:
    """Why screenshots cannot be taken here (``None``: they can)."""
    for exe in ("xvfb-run", "Xvfb", "rerun"):
        if shutil.which(exe) is None:
            return f"`{exe}` not on PATH (apt-get install xvfb; pip install rerun-sdk)"
    if not glob.glob("/usr/share/vulkan/icd.d/lvp_icd*.json"):
        return "no lavapipe Vulkan driver (apt-get install mesa-vulkan-drivers)"
    return None


def render(rrd: str | os.PathLike, png: str | os.PathLike, *, size: tuple[int, int] = SIZE,
           timeout: float = 600.0) -> Path:
    """Open ``rrd`` in the viewer under Xvfb and save what it shows to ``png``.

    ``timeout``: software rendering of a few 100,000 points takes about a
    minute on a loaded 2-core machine; the bound only stops a hung viewer.
    """
    reason = missing()
    if reason:
        raise RecordingError(f"cannot take screenshots: {reason}")
    png = Path(png)
    png.unlink(missing_ok=True)
    w, h = size
    cmd = ["xvfb-run", "-a", "-s", f"-screen 0 {w}x{h}x24", shutil.which("rerun"), "--renderer", "vulkan",
           # a viewer of its own on loopback: with the default port taken, rerun hands the file to
           # the viewer already there and exits
           "--bind", "127.0.0.1", "--port", "auto",
           "--window-size", f"{w}x{h}", "--screenshot-to", os.fspath(png), os.fspath(rrd)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "RERUN_ANALYTICS": "0"})
    if not png.exists():
        raise RecordingError(f"the viewer wrote no screenshot (exit {proc.returncode}): "
                             f"{(proc.stderr or proc.stdout)[-2000:]}")
    return png


def _split(rect: tuple[float, float, float, float], n: int, shares, horizontal: bool):
    x0, y0, x1, y1 = rect
    shares = list(shares) if shares is not None else [1.0] * n
    total = float(sum(shares))
    span = (x1 - x0) if horizontal else (y1 - y0)
    out, at = [], x0 if horizontal else y0
    for s in shares:
        step = span * s / total
        out.append((at, y0, at + step, y1) if horizontal else (x0, at, x1, at + step))
        at += step
    return out


def view_regions(bp, size: tuple[int, int] = SIZE) -> list[tuple[str, str, tuple[float, float, float, float]]]:
    """``(view name, view class, (x0, y0, x1, y1))`` in logical px of each view of the shown tab."""
    import rerun.blueprint as rrb

    out = []

    def walk(node, rect) -> None:
        if isinstance(node, rrb.View):
            out.append((node.name, type(node).__name__, rect))
            return
        kids = list(node.contents)
        kind = node.kind.name if hasattr(node.kind, "name") else str(node.kind)
        if kind == "Tabs":
            active = node.active_tab or 0
            if isinstance(active, str):
                active = next(i for i, k in enumerate(kids) if getattr(k, "name", None) == active)
            walk(kids[active], rect)
        elif kind in ("Horizontal", "Vertical"):
            shares = node.column_shares if kind == "Horizontal" else node.row_shares
            for kid, r in zip(kids, _split(rect, len(kids), shares, kind == "Horizontal")):
                walk(kid, r)
        elif kind == "Grid":
            cols = node.grid_columns or int(np.ceil(np.sqrt(len(kids))))
            rows = int(np.ceil(len(kids) / cols))
            for i, (row_rect) in enumerate(_split(rect, rows, None, False)):
                for j, r in enumerate(_split(row_rect, cols, None, True)):
                    if i * cols + j < len(kids):
                        walk(kids[i * cols + j], r)
    w, h = size
    walk(bp.root_container, (0.0, float(VIEWPORT_TOP), float(w), float(h - VIEWPORT_BOTTOM)))
    return out


def content_box(kind: str, rect: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """The part of a view's region that holds its data (plot area, log rows, text)."""
    x0, y0, x1, y1 = rect
    if kind == "TimeSeriesView":
        return x0 + _LEFT_AXIS, y0 + _TITLE, x1 - _MARGIN, y1 - _BOTTOM_AXIS
    if kind == "TextLogView":  # below the column headers
        return x0 + _MARGIN, y0 + 2 * _TITLE, x1 - _MARGIN, y1 - _MARGIN
    return x0 + _MARGIN, y0 + _TITLE, x1 - _MARGIN, y1 - _MARGIN


def ink(png: str | os.PathLike, bp, size: tuple[int, int] = SIZE) -> dict[str, float]:
    """Per view of the shown tab: the fraction of its content box that is not background.

    Plots count coloured pixels (the series colours are saturated; the grid and
    axis text are grey); text views count bright pixels (text on the dark theme).
    """
    from PIL import Image

    img = np.asarray(Image.open(png).convert("RGB")).astype(np.int16)
    scale = img.shape[1] / size[0]  # the viewer draws at the display's pixel ratio
    out = {}
    for name, kind, rect in view_regions(bp, size):
        x0, y0, x1, y1 = (int(round(v * scale)) for v in content_box(kind, rect))
        crop = img[y0:y1, x0:x1]
        if crop.size == 0:
            out[name] = 0.0
            continue
        if kind in ("TimeSeriesView", "StateTimelineView"):
            hit = (crop.max(axis=2) - crop.min(axis=2)) > 60
        else:
            hit = crop.mean(axis=2) > 120
        out[name] = float(hit.mean())
    return out


def blank_views(png: str | os.PathLike, bp, size: tuple[int, int] = SIZE, threshold: float = 0.002) -> list[str]:
    """The views of the shown tab with less than ``threshold`` of their content box inked."""
    return [name for name, frac in ink(png, bp, size).items() if frac < threshold]
