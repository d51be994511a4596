"""Screenshots of ``.rrd`` files in the real Rerun viewer, drawn in software (lavapipe).

:class:`HeadlessViewer` runs one ``rerun --headless`` (the viewer without an OS
window, on a loopback port) and takes screenshots through Rerun's viewer-control
API, as many as asked, so the viewer starts once; :func:`render` is one
screenshot.  :func:`view_regions` says where each view of a blueprint's shown tab
lands in that window, so a test can look at each one; :func:`blank_views` names
the views whose plot area is all background.
"""

from __future__ import annotations

import contextlib
import glob
import os
import signal
import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from rig.errors import RecordingError

SIZE = (1600, 1000)  # logical pixels of the viewer window
# where the viewport sits in the window (logical px): below the menu and tab bars, above the
# collapsed time panel, measured on the 0.46 viewer at SIZE
VIEWPORT_TOP, VIEWPORT_BOTTOM = 67, 27
_TITLE, _LEFT_AXIS, _BOTTOM_AXIS, _MARGIN = 30, 45, 22, 8  # a view's chrome around its content
TIMELINE = "time"  # the view's time since the run's first frame (rig.viewing.view)
SETTLED = 3  # frames in a row the same: the view is drawn (a margin over the one frame axes take to fit)


def missing(window: bool = False) -> str | None:
    """Why screenshots cannot be taken here (``None``: they can).

    ``window``: of a viewer in a window of its own X server (Xvfb), not headless.
    """
    for exe in ("Xvfb", "rerun") if window else ("rerun",):
        if shutil.which(exe) is None:
            return f"`{exe}` not on PATH (apt-get install xvfb; pip install rerun-sdk)"
    if not glob.glob("/usr/share/vulkan/icd.d/lvp_icd*.json"):
        return "no lavapipe Vulkan driver (apt-get install mesa-vulkan-drivers)"
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class HeadlessViewer:
    """One Rerun viewer without a window, for several screenshots; a context manager.

    ``size``: the window in logical pixels.  ``timeout``: how long the viewer may
    take to answer and to settle one screenshot; software rendering on a loaded
    2-core machine takes seconds, the bound only stops a hung viewer.  The
    viewer's settings and saved layouts live in a directory of its own, so none
    of the user's change what it draws.
    """

    def __init__(self, size: tuple[int, int] = SIZE, *, timeout: float = 120.0) -> None:
        self.size, self.timeout = size, timeout
        self._proc: subprocess.Popen | None = None
        self._home: tempfile.TemporaryDirectory | None = None
        self._client = None
        self._shown: set[str] = set()  # the recording IDs this viewer has shown

    def __enter__(self) -> HeadlessViewer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        """Start the viewer and wait until it answers."""
        reason = missing()
        if reason:
            raise RecordingError(f"cannot take screenshots: {reason}")
        import rerun as rr

        from rig.viewing.live import viewer_url

        self._home = tempfile.TemporaryDirectory(prefix="hilrig-viewer-")
        home = Path(self._home.name)
        env = {**os.environ, "RERUN_ANALYTICS": "0",
               **{k: str(home / k.lower()) for k in ("XDG_DATA_HOME", "XDG_CONFIG_HOME", "XDG_CACHE_HOME")}}
        w, h = self.size
        port = _free_port()
        self._log = home / "viewer.log"
        with open(self._log, "wb") as log:  # the viewer keeps its own copy of the descriptor
            self._proc = subprocess.Popen(
                [shutil.which("rerun"), "--headless", "--renderer", "vulkan", "--bind", "127.0.0.1",
                 "--port", str(port), "--window-size", f"{w}x{h}", "--hide-welcome-screen"],
                env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log,
                start_new_session=True)
        url = viewer_url(port)
        deadline = time.monotonic() + self.timeout
        while True:
            try:
                client = rr.Viewer.connect(url)  # connects at once: fails until the viewer listens
                client.get_state()
                break
            except Exception:  # not answering yet
                if self._proc.poll() is not None:
                    raise RecordingError(f"the viewer exited ({self._proc.returncode}): {self._tail()}")
                if time.monotonic() > deadline:
                    self.close()
                    raise RecordingError(f"the viewer did not answer within {self.timeout:g} s")
                time.sleep(0.1)
        # its start-up notices (software rasterizer, headless) would cover a corner of the view;
        # saved in the viewer's own directory above, not the user's
        client.set_settings({"show_notification_toasts": False})
        self._client = client

    @property
    def pid(self) -> int | None:
        """The viewer's process (its launcher's), None when it is not running."""
        return self._proc.pid if self._proc is not None else None

    def _tail(self) -> str:
        try:
            return self._log.read_text(errors="replace")[-2000:]
        except OSError:
            return ""

    def screenshot(self, rrd: str | os.PathLike, png: str | os.PathLike) -> Path:
        """Show ``rrd`` alone, paused at its end, and save what the viewer draws to ``png``.

        Drawn means settled: the viewer fits a plot's axes to its data a frame
        after the data arrives, so frames are taken until :data:`SETTLED` in a
        row are the same.
        """
        if self._client is None:
            raise RecordingError("the viewer is not running (start() it first)")
        png = Path(png)
        png.unlink(missing_ok=True)
        if self._shown:
            self._client.close("all")
        opened = self._client.open(os.fspath(rrd))
        if opened.store_ids and opened.store_ids[0] in self._shown:
            # a recording ID shown before: the viewer merges the new file into what it keeps of
            # that ID (every event twice in the PNG), so a new viewer shows it
            self.close()
            self.start()
            opened = self._client.open(os.fspath(rrd))
        if not opened.store_ids:
            raise RecordingError(f"the viewer opened nothing of {rrd}: {self._tail()}")
        client, store = self._client, opened.store_ids[0]
        self._shown.add(store)
        state = client.get_state()
        rec = next((r for r in state.recordings if r.store_id == store), None)
        line = None if rec is None else next((t for t in rec.timelines if t.name == TIMELINE), None)
        if line is not None:  # the whole run: the cursor at its end, not playing
            client.set_time(TIMELINE, duration=np.timedelta64(line.end, "ns"), play_state="paused",
                            recording=store)
        deadline = time.monotonic() + self.timeout
        image, same = client.take_screenshot(), 1  # each call waits for a newly painted frame
        while same < SETTLED:
            frame = client.take_screenshot()
            same = same + 1 if frame == image else 1
            image = frame
            if same < SETTLED and time.monotonic() > deadline:
                raise RecordingError(f"the view of {rrd} did not settle within {self.timeout:g} s")
        png.write_bytes(image)
        return png

    def close(self) -> None:
        """Stop the viewer (only the process this object started) and remove its directory."""
        proc, self._proc, self._client = self._proc, None, None
        self._shown = set()
        if proc is not None:  # its session: `rerun` may be a launcher whose child is the viewer
            for sig in (signal.SIGTERM, signal.SIGKILL):
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, sig)
                try:
                    proc.wait(15)
                    break
                except subprocess.TimeoutExpired:
                    continue
        if self._home is not None:
            self._home.cleanup()
            self._home = None


def render(rrd: str | os.PathLike, png: str | os.PathLike, *, size: tuple[int, int] = SIZE,
           timeout: float = 120.0) -> Path:
    """Open ``rrd`` in a headless viewer and save what it shows to ``png`` (one screenshot)."""
    with HeadlessViewer(size, timeout=timeout) as viewer:
        return viewer.screenshot(rrd, png)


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
