"""Fault campaign in lockstep: every corruption and loss detected, recording equals the link."""

from __future__ import annotations


import pytest

from firmware_sim.sensor_faults import (FaultySensors, SensorFault, SensorFaultKind, is_sensor_fault,
                                        load_sensor_faults, parse_sensor_fault)
from rig import registry
from rig.sim.faultcampaign import cases, electrostatic_study, format_rows, run_campaign
from rig.cli.main import main
from rig.errors import ConfigError


@pytest.fixture(scope="module")
def hydraulic_rows():
    return {r.fault.split(" (")[0].split(" 1")[0]: r for r in run_campaign("hydraulic", seconds=1.2)}


@pytest.mark.parametrize("name", ["drop", "corrupt", "duplicate", "delay", "reorder"])
def test_every_e2e_fault_is_detected(hydraulic_rows, name):
    row = next(r for k, r in hydraulic_rows.items() if k.startswith(name))
    assert row.injected > 5
    assert row.detected == row.injected
    assert row.latency_ms is not None and row.latency_ms[1] <= 3  # the next frame(s) of the ID
    assert row.frames_bus == row.frames_recorded > 1000
    assert row.events_recorded == row.detail["frames_affected"]  # one event per injected fault


def test_clean_run_has_no_false_alarm(hydraulic_rows):
    clean = hydraulic_rows["none"]
    assert clean.detected == 0 and clean.frames_bus == clean.frames_recorded > 1000


@pytest.mark.parametrize("name, lo_ms, hi_ms", [
    ("controller killed", 19, 22),        # the 20 ms watchdog plus one tick
    ("controller bus-off", 19, 22),
    ("device bus-off", 250, 451),         # 350 ms heartbeat timeout after a 100 ms heartbeat
])
def test_silence_is_detected_in_time(hydraulic_rows, name, lo_ms, hi_ms):
    row = next(r for k, r in hydraulic_rows.items() if k.startswith(name))
    assert row.detected == row.injected == 1
    assert lo_ms <= row.latency_ms[1] <= hi_ms
    assert "fail-safe" in row.reaction


def test_sensor_faults_detected_by_plausibility(hydraulic_rows):
    stuck = next(r for k, r in hydraulic_rows.items() if k.startswith("sensor stuck"))
    burst = next(r for k, r in hydraulic_rows.items() if k.startswith("sensor noise"))
    bias = next(r for k, r in hydraulic_rows.items() if k.startswith("sensor bias"))
    assert stuck.detected == burst.detected == 1 and bias.detected == 0
    assert 50 <= stuck.latency_ms[0] <= 52 and burst.latency_ms[0] < 50
    assert stuck.detail["samples_altered"]["stuck"] == 300


def test_table_has_one_row_per_case():
    text = format_rows(run_campaign("gyro", seconds=0.8, only=lambda c: c.name.startswith("drop")))
    assert len(text.splitlines()) == 2 + 2 and "drop 1 %" in text


@pytest.mark.parametrize("text, kind, signal, value", [
    ("stuck:signal=Position,start=2,end=3", SensorFaultKind.STUCK, "Position", 0.0),
    ("bias:signal=Gap,value=1e-8", SensorFaultKind.BIAS, "Gap", 1e-8),
    ("noise:signal=PosX,value=0.05", SensorFaultKind.NOISE, "PosX", 0.05),
])
def test_parse_sensor_fault(text, kind, signal, value):
    f = parse_sensor_fault(text)
    assert (f.kind, f.signal, f.value) == (kind, signal, value) and is_sensor_fault(text)
    assert not is_sensor_fault("drop:rate=0.1")


@pytest.mark.parametrize("text, needle", [
    ("stuck", "needs signal"), ("noise:signal=X", "standard deviation"),
    ("bias:signal=X,value=abc", "not a number"), ("stuck:signal=X,start=3,end=1", "window"),
    ("bias:signal=X,foo=1", "unknown sensor fault option"),
])
def test_bad_sensor_faults_name_the_problem(text, needle):
    with pytest.raises(ConfigError, match=needle):
        parse_sensor_fault(text)


def test_sensor_fault_window_seed_and_file(tmp_path):
    def samples(seed):
        dev = FaultySensors(registry.make_device("gyro"),
                            [SensorFault(SensorFaultKind.NOISE, "PosX", 0.002, 0.004, 0.5)], seed=seed)
        out = []
        for _ in range(6):
            dev.step()
            out.append(dev.sense()["PosX"])
        return out, dev.injected["noise"]
    a, n = samples(1)
    assert a == samples(1)[0] and a != samples(2)[0] and n == 2  # ticks 2 and 3 only
    path = tmp_path / "f.toml"
    path.write_text('[[fault]]\nkind = "drop"\nrate = 0.1\n[[fault]]\nkind = "stuck"\nsignal = "Gap"\n')
    assert [f.kind for f in load_sensor_faults(path)] == [SensorFaultKind.STUCK]


def test_electrostatic_study_no_contact():
    s = electrostatic_study(runs=6, duration=20.0)
    assert s.contacts == 0 and s.min_margin > 0.1
    assert 0.005 < s.frames_lost / s.frames_sent < 0.015


def test_campaign_cli(capsys):
    assert main(["campaign", "electrostatic", "--seconds", "0.8"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") >= len(cases("electrostatic")) + 3 and "controller killed" in out
