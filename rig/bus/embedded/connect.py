"""A node's side of the embedded bus's handshake, and the start of a server for a channel."""

from __future__ import annotations

import math
import os
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

from rig import lean
from rig.bus.embedded import wire
from rig.errors import BusError

_HSIZE = wire.HEADER.size
_PACKAGE_ROOT = str(Path(__file__).resolve().parents[3])  # holds the ``rig`` package


def handshake_flags(fd: bool | None, timing: str | None, own: bool, monitor: bool) -> int:
    flags = wire.H_MONITOR if monitor else 0
    if own:
        flags |= wire.H_OWN
    if fd is not None:
        flags |= wire.H_FD_GIVEN | (wire.H_FD if fd else 0)
    if timing is not None:
        flags |= wire.H_TIMING_GIVEN | (wire.H_IDEAL if timing == "ideal" else 0)
    return flags


def recv_record(sock: socket.socket, buf: bytearray, what: str) -> tuple:
    """One control record (blocking, with the socket's timeout); rest stays in ``buf``."""
    while True:
        if len(buf) >= _HSIZE:
            head = wire.HEADER.unpack_from(buf)
            end = _HSIZE + head[3]
            if len(buf) >= end:
                payload = bytes(buf[_HSIZE:end])
                del buf[:end]
                return head + (payload,)
        try:
            data = sock.recv(1 << 16)
        except socket.timeout:
            raise BusError(f"{what}: the server did not answer") from None
        if not data:
            raise ConnectionResetError(f"{what}: the server closed the connection")
        buf += data


def hello(sock: socket.socket, buf: bytearray, channel: str, *, bitrate: int | None,
           data_bitrate: int | None, fd: bool | None, timing: str | None, own: bool,
           monitor: bool) -> tuple:
    sock.sendall(wire.HEADER.pack(wire.HELLO, handshake_flags(fd, timing, own, monitor), 0, 0,
                                  bitrate or 0, float(data_bitrate or 0), float(wire.VERSION)))
    kind, flags, _, _, rate, data_rate, _, payload = recv_record(
        sock, buf, f"embedded bus channel {channel!r}")
    if kind == wire.REFUSE:
        raise BusError(f"embedded bus channel {channel!r} refused the connection: "
                       f"{payload.decode(errors='replace')}; open it with the bus's settings "
                       f"(see `rig bus stats --channel {channel}`) or stop its server")
    if kind != wire.WELCOME:
        raise BusError(f"embedded bus channel {channel!r}: unexpected answer {kind}")
    offset = wire.EPOCH.unpack(payload)[0] if len(payload) == wire.EPOCH.size else None
    if offset is not None and not (math.isfinite(offset) and 0 <= offset < 1e11):
        offset = None  # not an offset any clock gives: stamp with our own
    return bool(flags & wire.H_FD), "ideal" if flags & wire.H_IDEAL else "bitrate", rate, \
        int(data_rate), bool(flags & wire.H_DIRECT), offset


def start_server(channel: str, bitrate: int, data_bitrate: int | None, fd: bool, timing: str,
                  linger: float, timeout: float) -> None:
    """Start a detached server for ``channel`` and wait until it listens."""
    cmd = [sys.executable, "-c", lean.SERVER_MAIN, "--channel", channel,
           "--bitrate", str(bitrate), "--timing", timing, "--auto", "--linger", str(linger)]
    if fd:
        cmd.append("--fd")
    if data_bitrate:
        cmd += ["--data-bitrate", str(data_bitrate)]
    if hasattr(os, "fork"):
        cmd.append("--detach")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (_PACKAGE_ROOT, env.get("PYTHONPATH")) if p)
    log_path = wire.runtime_dir() / f"{channel}.log"
    r, w = os.pipe()
    try:
        # never through a link: a planted one would make this append elsewhere
        with os.fdopen(wire.open_private(log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT),
                       "ab") as log:
            proc = subprocess.Popen(cmd + ["--ready-fd", str(w)], pass_fds=(w,), env=env,
                                    stdin=subprocess.DEVNULL, stdout=log, stderr=log)
        os.close(w)
        w = -1
        answer = b""
        deadline = time.monotonic() + timeout
        while not answer.endswith(b"\n"):
            ready, _, _ = select.select([r], [], [], max(0.0, deadline - time.monotonic()))
            chunk = os.read(r, 512) if ready else b""
            if not chunk:
                break
            answer += chunk
        if hasattr(os, "fork"):
            proc.wait(timeout)  # the forking parent, gone at once (else: the server itself)
    except (OSError, subprocess.SubprocessError) as exc:
        raise BusError(f"cannot start the embedded bus server for channel {channel!r}: "
                       f"{exc}") from exc
    finally:
        os.close(r)
        if w >= 0:
            os.close(w)
    if answer.strip() != b"ok":
        why = answer.decode(errors="replace").strip() or "it exited without a word"
        raise BusError(f"the embedded bus server for channel {channel!r} did not start ({why}); "
                       f"see {log_path}")
