"""Fault specs and the injector: parsing, determinism, each kind's effect."""

from __future__ import annotations

import can
import pytest

from rig.errors import ConfigError
from rig.faults.specs import FaultInjector, FaultKind, FaultSpec, load_fault_file, parse_fault_flag


def frame(fid: int = 0x181, data: bytes = b"\x01\x02\x03\x04") -> can.Message:
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False)


@pytest.mark.parametrize("text, kind, ids, rate", [
    ("drop", FaultKind.DROP, frozenset(), 1.0),
    ("drop:ids=0x181,rate=0.25", FaultKind.DROP, frozenset({0x181}), 0.25),
    ("corrupt:ids=0x181+0x201,bits=2", FaultKind.CORRUPT, frozenset({0x181, 0x201}), 1.0),
    ("bus-off:device=hydraulic,start=1,end=2", FaultKind.BUS_OFF, frozenset({1, 2}), 1.0),
])
def test_parse_flag(text, kind, ids, rate):
    spec = parse_fault_flag(text, {"hydraulic": [1, 2]})
    assert (spec.kind, spec.ids, spec.rate) == (kind, ids, rate)


@pytest.mark.parametrize("text, needle", [
    ("explode", "unknown fault kind"),
    ("drop:rate=2", "probability"),
    ("drop:rat=0.1", "unknown fault option"),
    ("drop:ids=zz", "not an integer"),
    ("drop:rate", "not key=value"),
    ("delay:start=3,end=1", "before start"),
    ("drop:device=nosuch", "unknown device"),
])
def test_bad_flags_name_the_problem(text, needle):
    with pytest.raises(ConfigError, match=needle):
        parse_fault_flag(text, {"hydraulic": [1]})


def test_fault_file_round_trip_and_errors(tmp_path):
    good = tmp_path / "f.toml"
    good.write_text('[[fault]]\nkind = "drop"\nids = [0x181]\nrate = 0.01\n'
                    '[[fault]]\nkind = "babble"\nrate = 500\nstart = 1.0\nend = 2.0\n')
    specs = load_fault_file(good)
    assert [s.kind for s in specs] == [FaultKind.DROP, FaultKind.BABBLE]
    assert specs[0].ids == frozenset({0x181})
    bad = tmp_path / "bad.toml"
    bad.write_text("[[fault]\nkind=")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_fault_file(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_fault_file(tmp_path / "missing.toml")


def test_drop_rate_is_seeded_and_near_its_rate():
    spec = FaultSpec(FaultKind.DROP, rate=0.1)
    runs = []
    for _ in range(2):
        inj = FaultInjector([spec], seed=7)
        runs.append([len(inj.process(frame(), i * 1e-3)) for i in range(20000)])
    assert runs[0] == runs[1]
    dropped = runs[0].count(0)
    assert 1700 < dropped < 2300  # binomial(20000, 0.1): mean 2000, sd 42


def test_only_matching_ids_and_window():
    inj = FaultInjector([FaultSpec(FaultKind.DROP, ids=frozenset({0x181}), start=1.0, end=2.0)])
    assert inj.process(frame(0x181), 0.5) and inj.process(frame(0x201), 1.5)
    assert inj.process(frame(0x181), 1.5) == []
    assert inj.process(frame(0x181), 2.0)


def test_corrupt_flips_exactly_n_bits():
    inj = FaultInjector([FaultSpec(FaultKind.CORRUPT, bits=3)], seed=3)
    original = frame(data=bytes(8))
    (_, out), = inj.process(original, 0.0)
    assert sum(bin(b).count("1") for b in out.data) == 3 and bytes(original.data) == bytes(8)


def test_delay_duplicate_reorder():
    inj = FaultInjector([FaultSpec(FaultKind.DELAY, delay=0.003)])
    assert inj.process(frame(), 1.0)[0][0] == pytest.approx(1.003)
    inj = FaultInjector([FaultSpec(FaultKind.DUPLICATE)])
    assert len(inj.process(frame(), 0.0)) == 2
    inj = FaultInjector([FaultSpec(FaultKind.REORDER, ids=frozenset({0x181}))])
    assert inj.process(frame(0x181, b"\x01"), 0.0) == []
    out = inj.process(frame(0x201, b"\x02"), 0.001)
    assert [m.arbitration_id for _, m in out] == [0x201, 0x181]


def test_babble_rate_and_log():
    inj = FaultInjector([FaultSpec(FaultKind.BABBLE, rate=2000, start=0.0, end=1.0, babble_id=0x010)])
    frames = []
    for i in range(1500):
        frames += inj.babble(i * 1e-3)
    assert len(frames) == 2000 and {m.arbitration_id for m in frames} == {0x010}
    assert inj.counts() == {"babble": 2000}
