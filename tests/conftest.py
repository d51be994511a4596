"""Shared fixtures: bus nodes in their own processes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PURE_ENV = "HILRIG_PURE_PYTHON"  # rig.bus.embedded.wire.PURE_ENV

# One node: opens the bus, says "ready", then follows commands from stdin
# ("send <json frames>", "periodic <json frame> <period> <count>", "recv <n> <timeout>",
# "quit"), printing every received frame as a JSON line.
NODE = r'''
import json, sys, time
import can
from rig.bus.embedded.client import EmbeddedBus

def frame(f):
    ident, ext, rtr, fd, brs, data = f
    return can.Message(arbitration_id=ident, is_extended_id=ext, is_remote_frame=rtr,
                       is_fd=fd, bitrate_switch=brs, data=bytes.fromhex(data),
                       dlc=8 if rtr else None)

bus = EmbeddedBus(**json.loads(sys.argv[1]))
print(json.dumps({"ready": True}), flush=True)
for line in sys.stdin:
    cmd, _, arg = line.strip().partition(" ")
    if cmd == "send":
        for f in json.loads(arg):
            bus.send(frame(f))
    elif cmd == "periodic":
        f, period, count = json.loads(arg)
        msg, t = frame(f), time.monotonic()
        for k in range(count):
            t += period
            time.sleep(max(0.0, t - time.monotonic()))
            bus.send(msg)
    elif cmd == "recv":
        n, timeout = json.loads(arg)
        for _ in range(n):
            m = bus.recv(timeout)
            if m is None:
                break
            print(json.dumps({"rx": [m.arbitration_id, m.is_extended_id, m.is_remote_frame,
                                     m.is_fd, m.bitrate_switch, bytes(m.data).hex(), m.dlc,
                                     m.timestamp, m.sof_timestamp, m.is_rx]}), flush=True)
    elif cmd == "quit":
        break
    print(json.dumps({"done": cmd}), flush=True)
bus.shutdown()
'''


class Node:
    """A bus node in its own process."""

    def __init__(self, script: Path, **bus: object) -> None:
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        self.proc = subprocess.Popen([sys.executable, str(script), json.dumps(bus)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     env=env)
        self.rx: list[list] = []

    def wait(self, key: str) -> None:
        for line in self.proc.stdout:  # type: ignore[union-attr]
            event = json.loads(line)
            if "rx" in event:
                self.rx.append(event["rx"])
            elif key in event:
                return
        raise AssertionError(f"node exited early (code {self.proc.wait()})")

    def do(self, cmd: str, arg: object = None, wait: bool = True) -> None:
        self.proc.stdin.write(f"{cmd} {json.dumps(arg)}\n")  # type: ignore[union-attr]
        self.proc.stdin.flush()  # type: ignore[union-attr]
        if wait:
            self.wait("done")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.do("quit", wait=False)
            self.proc.communicate(timeout=20)


@pytest.fixture(params=["c", "python"])
def per_frame_path(request, monkeypatch):
    """The embedded bus's per-frame path: its C module, or the Python one it falls back to.

    Set in the environment, so the nodes' processes and their server take it too.
    """
    if request.param == "c":
        pytest.importorskip("rig.bus.embedded._fast",
                            reason="the C per-frame path is not built (no compiler at install)")
        monkeypatch.delenv(PURE_ENV, raising=False)
    else:
        monkeypatch.setenv(PURE_ENV, "1")
    return request.param


@pytest.fixture
def nodes(tmp_path, monkeypatch):
    run_dir = tmp_path / "rt"
    assert len(str(run_dir / "t.sock")) < 100  # AF_UNIX path limit
    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(run_dir))
    script = tmp_path / "node.py"
    script.write_text(NODE)
    started: list[Node] = []

    def start(**bus: object) -> Node:
        bus.setdefault("linger", 0.3)
        node = Node(script, **bus)
        started.append(node)
        return node

    def ready(*ns: Node) -> None:
        for n in ns:
            n.wait("ready")

    start.ready = ready  # type: ignore[attr-defined]
    yield start
    for n in started:
        n.close()
    sock = run_dir / "t.sock"
    deadline = time.monotonic() + 5
    while sock.exists() and time.monotonic() < deadline:
        time.sleep(0.05)  # test teardown only: the server lingers 0.3 s then removes it
    assert not sock.exists(), "the auto-started server did not exit after its last node"


def std(ident: int, data: bytes = b"\x00" * 8) -> list:
    return [ident, False, False, False, False, data.hex()]
