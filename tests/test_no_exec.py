"""No code is generated from data: DBCs, wire bytes and files are data (a user brings their own).

Guards the codec and the E2E check, which once compiled Python source per DBC
message and per received payload length.
"""

from __future__ import annotations

import re
from pathlib import Path

from conftest import PACKAGES
from rig.protocol import load_protocol

ROOT = Path(__file__).resolve().parents[1]
CALL = re.compile(r"(?<![\w.])(exec|eval)\s*\(|(?<![\w.])compile\s*\(")


def test_no_exec_eval_or_compile_in_the_package():
    hits = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            for n, line in enumerate(path.read_text().splitlines(), 1):
                if CALL.search(line.split("#", 1)[0]):
                    hits.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not hits, "\n".join(hits)


def test_the_codecs_run_code_of_the_codec_module():
    # the closures of codec.py, or the methods of its C layout (rig/protocol/_codec.c), which
    # fall back to those closures: code written once, tables built from the DBC
    codec_file = str(ROOT / "rig" / "protocol" / "codec.py")
    for device in ("hydraulic", "gyro", "electrostatic"):
        for codec in load_protocol(device).codecs:
            for f in (codec.encode, codec.decode):
                if hasattr(f, "__code__"):
                    assert f.__code__.co_filename == codec_file
                else:
                    assert codec.compiled and type(f.__self__).__module__ == "rig.protocol._codec"
