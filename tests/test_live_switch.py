"""``rig run --view`` twice into one running Rerun viewer: the viewer shows the second run.

A real viewer (``rerun --renderer vulkan`` in a window of its own Xvfb, drawn by lavapipe)
listens on a free loopback port; a hydraulic run streams to it, then a gyro run whose
recording has the same file name (``a/run.mcap``, ``b/run.mcap``).  Rerun's viewer-control
API (``rerun.Viewer``) says what the viewer shows and takes its screenshot: the second run
is a new recording, the active one, in its own layout with every view of the device tab
drawn, and the first run's recording received nothing of it.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
from pathlib import Path

import pytest

from conftest import wait_for
from rig.viewing.live import LiveView, viewer_url
from rig.realtime.conductor import Rig, RigSettings
from rig.viewing.screenshot import SIZE, blank_views, ink, missing
from rig.viewing.view import contents_of

rr = pytest.importorskip("rerun")
pytestmark = [pytest.mark.screenshot, pytest.mark.realtime]
RUNS = (("hydraulic", "bc-td", "test2", "a"), ("gyro", "rbf-bs", "sine", "b"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _display(xvfb: subprocess.Popen, fd: int) -> str:
    """The display number Xvfb writes to ``-displayfd`` once it serves ("": it exited first)."""
    out = b""
    while not out.endswith(b"\n"):
        chunk = os.read(fd, 64)  # EOF when Xvfb exits: no hang
        if not chunk:
            break
        out += chunk
    return out.decode().strip()


def _stop(proc: subprocess.Popen) -> None:
    """Stop ``proc`` and what it started (its own session: the viewer's binary is a child)."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(15)


def _state(viewer):
    try:
        return viewer.get_state()
    except Exception:  # not answering yet
        return None


def _connect(url: str):
    try:
        client = rr.Viewer.connect(url)  # connects at once: fails until the viewer listens
    except ConnectionError:
        return None
    return client if _state(client) is not None else None


@pytest.fixture
def viewer(tmp_path):
    reason = missing(window=True)
    if reason:
        pytest.skip(reason)
    read, write = os.pipe()
    xvfb = subprocess.Popen(["Xvfb", "-displayfd", str(write), "-screen", "0", f"{SIZE[0]}x{SIZE[1]}x24",
                             "-nolisten", "tcp"], pass_fds=(write,), start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(write)
    procs = [xvfb]
    try:
        display = _display(xvfb, read)
        if not display:
            pytest.skip(f"Xvfb exited ({xvfb.wait(15)}) without serving a display")
        port = _free_port()
        home = tmp_path / "home"  # the viewer's settings and saved layouts: none of the user's
        env = {**os.environ, "DISPLAY": f":{display}", "RERUN_ANALYTICS": "0",
               **{k: str(home / k.lower()) for k in ("XDG_DATA_HOME", "XDG_CONFIG_HOME", "XDG_CACHE_HOME")}}
        procs.append(subprocess.Popen(
            ["rerun", "--renderer", "vulkan", "--bind", "127.0.0.1", "--port", str(port),
             "--window-size", f"{SIZE[0]}x{SIZE[1]}", "--hide-welcome-screen"],
            env=env, start_new_session=True, stdout=subprocess.DEVNULL,
            stderr=open(tmp_path / "viewer.log", "wb")))
        url = viewer_url(port)
        # a window drawn in software: starting takes seconds on a loaded 2-core machine
        client = wait_for(lambda: _connect(url), "the viewer answering get_state", 60.0, watch=procs)
        yield url, client, procs
    finally:
        os.close(read)
        for proc in reversed(procs):
            _stop(proc)


def _run(tmp_path: Path, url: str, device: str, law: str, scenario: str, folder: str):
    (tmp_path / folder).mkdir()
    # the view is the subject, not the watchdog: 500 ms rides out a stall of a loaded machine
    settings = RigSettings(device=device, law=law, scenario=scenario, duration_s=2.0, seed=0,
                           watchdog_ms=500, path=tmp_path / folder / "run.mcap", bus_flags=(),
                           view_url=url)
    outcome = Rig(settings).run()
    assert outcome.ok, outcome.problems
    return outcome


def _time_end(recording) -> int | None:
    return next((t.end for t in recording.timelines if t.name == "time"), None)


def _arrived(client, before: set[str], seconds: float):
    """The state once a recording not in ``before`` is active and holds ``seconds`` of ``time``."""
    state = _state(client)
    if state is None or state.active_recording in before:
        return None
    active = next((r for r in state.recordings if r.store_id == state.active_recording), None)
    end = None if active is None else _time_end(active)
    return state if end is not None and end >= seconds * 1e9 else None


def test_a_running_viewer_shows_the_second_run(tmp_path, viewer):
    url, client, procs = viewer
    seen: set[str] = set()
    ends: dict[str, int | None] = {}
    for device, law, scenario, folder in RUNS:
        _run(tmp_path, url, device, law, scenario, folder)
        # the live node flushed before it exited; the viewer takes it in on its own time.
        # 1.5 s of a 2 s run: its time axis starts at the first frame, after the boot
        state = wait_for(lambda: _arrived(client, seen, 1.5), f"the {device} run active in the viewer",
                         60.0, watch=procs)
        new = {r.store_id for r in state.recordings} - seen
        assert new == {state.active_recording}, (new, state.active_recording)
        # the earlier runs' recordings took nothing of this one
        assert {r.store_id: _time_end(r) for r in state.recordings if r.store_id in seen} == ends
        seen |= new
        ends = {r.store_id: _time_end(r) for r in state.recordings}
    device, law, scenario, _folder = RUNS[-1]
    expected = LiveView(None, device, law=law, scenario=scenario).blueprint()
    assert {v.name for v in state.views} == {name for name, _ in contents_of(expected)}
    png = tmp_path / "second.png"
    png.write_bytes(client.take_screenshot())
    assert not blank_views(png, expected), ink(png, expected)
