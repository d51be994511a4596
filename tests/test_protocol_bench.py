"""The codec benchmark runs and prints one row per cyclic frame (tiny counts)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from rig.protocol import DEVICES, load_protocol

BENCH = Path(__file__).resolve().parents[1] / "bench" / "bench_codec.py"


def test_bench_codec_prints_every_cyclic_frame(capsys) -> None:
    spec = importlib.util.spec_from_file_location("bench_codec", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--number", "20", "--repeat", "1"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.split() and line.split()[0].endswith(
        ("_Sensors", "_Command", "_Status"))]
    assert [r.split()[0] for r in rows] == [c.name for d in DEVICES for c in load_protocol(d).cyclic]
    for row in rows:
        ours, theirs = float(row.split()[3]), float(row.split()[4])
        assert ours > 0 and theirs > 0
