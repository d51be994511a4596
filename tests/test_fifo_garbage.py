"""Garbage written into a node's FIFO (issue 13, point 3): skipped, counted, never a crash.

The attack: any process of the user may write into ``<channel>.rx/*``; a 25-byte record header
claiming 60,000 bytes made the controller and the recorder die ("SyntaxError: too many nested
parentheses", from an E2E CRC compiled for that length).  Now each received record is checked
(rig.bus.embedded.messages.frame_ok, the same rules in _fast.c), anything else is skipped to the
next byte that can start a record and counted in ``bad_records``, and honest frames go on.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from rig.bus.embedded import direct, wire
from rig.bus.embedded.client import EmbeddedBus
from rig.protocol import E2EReceiver, E2EStatus, load_protocol

from conftest import ROOT, wait_for

pytestmark = pytest.mark.skipif(not direct.available(), reason="no named pipes here")

_H = wire.HEADER.pack
NAN, INF = float("nan"), float("inf")
GARBAGE = {  # none holds a byte 0x01 that starts a header passing frame_ok (checked below)
    "header claiming 60000 bytes": _H(wire.FRAME, 0, 8, 60000, 0x181, 5.0, 5.0),
    "same, then its 'payload'": _H(wire.FRAME, 0, 8, 60000, 0x181, 5.0, 5.0) + b"(" * 3000,
    "STATS claiming 60000 bytes": _H(wire.STATS, 0, 0, 60000, 0, 0.0, 0.0),
    "NaN times": _H(wire.FRAME, 0, 8, 8, 0x181, NAN, NAN) + bytes(8),
    "inf end of frame": _H(wire.FRAME, 0, 8, 8, 0x181, 1.0, INF) + bytes(8),
    "end before start": _H(wire.FRAME, 0, 8, 8, 0x181, 2.0, 1.0) + bytes(8),
    "unknown flag bits": _H(wire.FRAME, 0x80, 8, 8, 0x181, 1.0, 1.0) + bytes(8),
    "DLC 9 on classic": _H(wire.FRAME, 0, 9, 9, 0x181, 1.0, 1.0) + bytes(9),
    "FD length 13": _H(wire.FRAME, wire.FD, 13, 13, 0x181, 1.0, 1.0) + bytes(13),
    "11-bit ID 0x800": _H(wire.FRAME, 0, 0, 0, 0x800, 1.0, 1.0),
    "random bytes": random.Random(13).randbytes(4000).replace(b"\x01", b"\x02"),
    "a lone kind byte": b"\x01",
}


def _honest(k: int) -> can.Message:
    return can.Message(arbitration_id=0x100 + k % 16, is_extended_id=False,
                       data=k.to_bytes(4, "little"))


def _write_into(fifo: Path, data: bytes) -> None:
    """As the attacker does: open the FIFO for writing and write, without waiting."""
    fd = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)


def test_the_garbage_holds_no_valid_header():
    """Not even shifted: the attack's header holds a 0x01 (in its ID), whose 'times' are ~0."""
    from rig.bus.embedded.messages import JOIN_SLACK_S, split_frames
    joined = time.monotonic() - JOIN_SLACK_S  # what a node that opens the bus now takes
    for name, data in GARBAGE.items():
        records, _, bad, _ = split_frames(data + bytes(100), min_time=joined)
        assert records == [] and bad == 1, name


@pytest.mark.parametrize("timing", ["ideal", "bitrate"])
def test_a_node_skips_garbage_in_its_fifo_and_keeps_receiving(per_frame_path, tmp_path,
                                                              monkeypatch, timing):
    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(tmp_path / "rt"))
    tx = EmbeddedBus("g", timing=timing, linger=0.3)
    rx = EmbeddedBus("g", timing=timing, linger=0.3)
    try:
        assert (rx._frames is not None) == (per_frame_path == "c")
        if timing == "bitrate":  # the C timeline, or the Python View
            assert (rx._timed is not None) == (per_frame_path == "c")
        fifo = rx._direct._fifo
        k = 0
        for name, data in GARBAGE.items():
            _write_into(fifo, data)
            sent = [_honest(k + i) for i in range(5)]
            k += 5
            for m in sent:
                tx.send(m)
            got = [rx.recv(10) for _ in sent]  # 10 s: a loaded machine delivers in ms
            order = sorted if timing == "bitrate" else list  # bitrate: arbitration reorders IDs
            assert order(bytes(m.data) for m in got if m is not None) == \
                order(bytes(m.data) for m in sent), f"after {name}"
            assert all(abs(m.timestamp - time.time()) < 60 for m in got)  # epoch seconds
        assert rx.recv(0.05) is None  # nothing forged out of the garbage
        assert rx.bad_records == len(GARBAGE)  # one per write: honest frames between
    finally:
        tx.shutdown()
        rx.shutdown()


def test_the_e2e_check_of_any_length_is_plain_code():
    """The crash's second half: a long frame of an E2E ID is a CRC error, not a compile."""
    sensors = load_protocol("hydraulic").sensors.frame_id
    rx = E2EReceiver()
    for n in (2, 9, 64, 60000):
        assert rx.check(sensors, bytes(n)).status in set(E2EStatus)


RECORDER = [sys.executable, "-m", "rig.cli.main", "record", "--interface", "hilrig",
            "--channel", "g", "--bus-timing", "ideal", "--quiet", "--devices", "hydraulic"]


@pytest.mark.realtime
def test_a_recorder_process_survives_the_attack_and_records_every_honest_frame(tmp_path):
    """The attack as found: garbage into every FIFO of the run's bus, a recorder on it."""
    from rig.recording.reader import Truncation, read_messages

    rt = tmp_path / "rt"
    env = dict(os.environ, HILRIG_RUNTIME_DIR=str(rt), PYTHONPATH=str(ROOT))
    out = tmp_path / "rec.mcap"
    old = os.environ.get("HILRIG_RUNTIME_DIR")
    os.environ["HILRIG_RUNTIME_DIR"] = str(rt)
    tx = EmbeddedBus("g", timing="ideal", linger=0.5)
    rec = subprocess.Popen(RECORDER + ["--out", str(out)], env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        ours = {tx._direct._fifo.name}
        rx_dir = direct.fifo_dir("g")
        # the recorder has joined once a FIFO not ours nor the counting server's is there
        wait_for(lambda: len(set(os.listdir(rx_dir)) - ours) >= 2, "the recorder's FIFO",
                 30.0, watch=[rec])
        for name in os.listdir(rx_dir):
            if name not in ours:
                _write_into(rx_dir / name, GARBAGE["header claiming 60000 bytes"])
        sent = [_honest(k) for k in range(200)]
        for m in sent:
            tx.send(m)
        want = {bytes(m.data) for m in sent}

        def recorded() -> bool:  # the file is flushed every 100 ms while it is written
            try:
                got = {bytes(m.data) for m in read_messages(out, truncation=Truncation.STOP)}
            except Exception:  # not yet a readable MCAP start
                return False
            return want <= got
        wait_for(recorded, "every honest frame in the recording", 30.0, watch=[rec])
        rec.send_signal(signal.SIGINT)
        stdout, stderr = rec.communicate(timeout=30)
        assert rec.returncode == 0, stderr
        assert want <= {bytes(m.data) for m in read_messages(out)}
    finally:
        if rec.poll() is None:
            rec.kill()
            rec.wait()
        tx.shutdown()
        if old is None:
            del os.environ["HILRIG_RUNTIME_DIR"]
        else:
            os.environ["HILRIG_RUNTIME_DIR"] = old
