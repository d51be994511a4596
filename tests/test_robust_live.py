"""``rig run --view`` never streams to a stranger's listener on the viewer's port."""

from __future__ import annotations

import socket

import pytest

from rig.viewing import live
from rig.errors import RigError
from robust_helpers import settings


@pytest.fixture
def squatter():
    """A listener on a free loopback port that is not a Rerun viewer (this test's own socket)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        s.setblocking(False)
        yield s


def received(s: socket.socket) -> int:
    """Bytes the squatter got on every connection made to it."""
    total = 0
    while True:
        try:
            conn, _ = s.accept()
        except BlockingIOError:
            return total
        with conn:
            conn.setblocking(False)
            try:
                while chunk := conn.recv(65536):
                    total += len(chunk)
            except BlockingIOError:
                pass


def test_ensure_viewer_refuses_a_listener_that_is_not_our_viewer(squatter):
    port = squatter.getsockname()[1]
    with pytest.raises(RigError, match=rf"127.0.0.1:{port} is held by pid \d+"):
        live.ensure_viewer(port)
    assert received(squatter) == 0


@pytest.mark.realtime
def test_rig_run_view_refuses_the_squatted_port(squatter, tmp_path, monkeypatch):
    from rig.realtime.conductor import Rig
    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(tmp_path / "rt"))
    monkeypatch.setattr(live, "DEFAULT_PORT", squatter.getsockname()[1])
    rig = Rig(settings(tmp_path, 2.0, view=True))
    outcome = rig.run()
    assert not outcome.ok and "not a Rerun viewer of yours" in outcome.problems[0], outcome.problems
    assert not any(c.name in ("device", "controller", "live") for c in rig.children)
    assert all(not c.alive() for c in rig.children)
    assert received(squatter) == 0
