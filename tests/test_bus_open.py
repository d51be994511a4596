"""Opening a bus from arguments, environment and config file; the CLI flags; socketcan."""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from rig.bus import add_bus_arguments, bus_kwargs_from_args, open_bus
from rig.cli import bus as bus_cli
from rig.errors import BusError

ROOT = Path(__file__).resolve().parents[1]


def _af_can_missing() -> str | None:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (AttributeError, OSError) as exc:
        return f"socket.AF_CAN cannot be opened here: {exc}"
    return None


@pytest.fixture(autouse=True)
def clean_env(tmp_path, monkeypatch):
    for key in list(os.environ):
        if key.startswith("CAN_"):
            monkeypatch.delenv(key)
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.canrc of the user
    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(tmp_path / "rt"))
    monkeypatch.setattr("can.util.CONFIG_FILES", [str(tmp_path / "can.conf")])


def test_default_is_the_embedded_bus():
    with open_bus(timing="ideal", linger=0.2) as bus:
        assert bus.channel == "rig0"
        assert (bus.bitrate, bus.fd, bus.timing) == (1_000_000, False, "ideal")


@pytest.mark.parametrize("source", ["args", "env", "env_json", "file"])
def test_settings_precedence(tmp_path, monkeypatch, source):
    conf = tmp_path / "can.conf"
    conf.write_text("[default]\ninterface = hilrig\nchannel = fromfile\nbitrate = 250000\n")
    if source in ("args", "env", "env_json"):
        monkeypatch.setenv("CAN_CHANNEL", "fromenv")
        monkeypatch.setenv("CAN_BITRATE", "500000")
    if source == "env_json":
        monkeypatch.setenv("CAN_CONFIG", json.dumps({"timing": "ideal"}))
    kwargs = dict(channel="fromargs", bitrate=125_000) if source == "args" else {}
    with open_bus(config_file=str(conf), linger=0.2, **kwargs) as bus:
        expected = {"args": ("fromargs", 125_000), "env": ("fromenv", 500_000),
                    "env_json": ("fromenv", 500_000), "file": ("fromfile", 250_000)}[source]
        assert (bus.channel, bus.bitrate) == expected
        assert bus.timing == ("ideal" if source == "env_json" else "bitrate")


@pytest.mark.parametrize("kwargs,env,words", [
    (dict(interface="nosuchbus"), {}, "unknown CAN interface 'nosuchbus'"),
    ({}, {"CAN_BITRATE": "fast"}, "bitrate 'fast'"),
    (dict(bitrate=0), {}, "positive whole number"),
    (dict(bitrate=10), {}, "1000..16000000"),
    (dict(bitrat=500_000), {}, "unknown option.*bitrat"),
    (dict(interface="virtual", channel="x", timing="ideal"), {}, "embedded bus only"),
    (dict(channel="no/slash"), {}, "plain name"),
    ({}, {"CAN_CONFIG": "{not json"}, "CAN_CONFIG is not valid JSON"),
])
def test_bad_settings_give_one_clear_bus_error(monkeypatch, kwargs, env, words):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(BusError, match=words) as err:
        open_bus(**kwargs)
    assert "\n" not in str(err.value)


def test_a_server_that_cannot_start(monkeypatch, tmp_path):
    run_dir = tmp_path / "rt"
    (run_dir / "x.bus").mkdir(parents=True)  # where the server writes its bus file
    run_dir.chmod(0o700)
    monkeypatch.setenv("HILRIG_RUNTIME_DIR", str(run_dir))
    with pytest.raises(BusError, match="did not start") as err:
        open_bus(channel="x")
    assert "Is a directory" in str(err.value) and "x.log" in str(err.value)


def test_socketcan_without_af_can_says_what_to_do():
    if _af_can_missing() is None:
        pytest.skip("AF_CAN works here: the error path cannot be shown")
    with pytest.raises(BusError, match="no SocketCAN") as err:
        open_bus(interface="socketcan", channel="vcan0")
    assert isinstance(err.value.__cause__, OSError)


@pytest.mark.vcan
@pytest.mark.skipif(_af_can_missing() is not None, reason=str(_af_can_missing()))
def test_socketcan_vcan0_round_trip():
    try:
        a = open_bus(interface="socketcan", channel="vcan0", receive_own_messages=True)
    except BusError as exc:
        pytest.skip(f"vcan0 missing: {exc}")
    import can
    with a, open_bus(interface="socketcan", channel="vcan0") as b:
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        got = b.recv(2)
        assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == b"\x01\x02"


@pytest.mark.vcan
@pytest.mark.skipif(_af_can_missing() is not None, reason=str(_af_can_missing()))
def test_missing_vcan_device_gives_the_commands():
    with pytest.raises(BusError, match="ip link add dev vcan9 type vcan"):
        open_bus(interface="socketcan", channel="vcan9")


@pytest.mark.parametrize("argv,expected", [
    ([], {}),
    (["--interface", "socketcan", "--channel", "vcan0", "--bitrate", "500000", "--fd"],
     {"interface": "socketcan", "channel": "vcan0", "bitrate": 500_000, "fd": True}),
    (["--bus-timing", "ideal", "--data-bitrate", "2e6", "--no-fd"],
     {"timing": "ideal", "data_bitrate": 2_000_000, "fd": False}),
])
def test_bus_flags_round_trip_to_open_bus_arguments(argv, expected):
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    assert bus_kwargs_from_args(parser.parse_args(argv)) == expected


@pytest.mark.parametrize("argv", [["--bitrate", "fast"], ["--bitrate", "-1"],
                                  ["--bus-timing", "exact"]])
def test_bad_bus_flags_are_usage_errors(argv, capsys):
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    with pytest.raises(SystemExit) as exc:
        parser.parse_args(argv)
    assert exc.value.code == 2


def _rig(*argv: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rig.cli.main", *argv], capture_output=True,
                          text=True, env=env, timeout=60)


@pytest.mark.realtime
@pytest.mark.parametrize("extra,delivery", [((), "direct"), (("--relay",), "server"),
                                            (("--bus-timing", "ideal"), "direct"),
                                            (("--bus-timing", "ideal", "--relay"), "server")])
def test_rig_bus_serve_and_stats(tmp_path, extra, delivery):
    env = dict(os.environ, PYTHONPATH=str(ROOT), HILRIG_RUNTIME_DIR=str(tmp_path / "rt"))
    assert _rig("bus", "stats", "--channel", "cli", env=env).returncode == 1
    server = subprocess.Popen([sys.executable, "-m", "rig.cli.main", "bus", "serve",
                               "--channel", "cli", "--bitrate", "500000", *extra],
                              stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert "serving embedded bus 'cli'" in server.stderr.readline()
        again = _rig("bus", "serve", "--channel", "cli", env=env)
        assert again.returncode == 1 and "already serves" in again.stderr
        sender = subprocess.run([sys.executable, "-c", (
            "import can; from rig.bus import open_bus\n"
            "with open_bus(channel='cli') as b:\n"
            "    [b.send(can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False))"
            " for _ in range(5)]\n")], env=env, timeout=60)
        assert sender.returncode == 0
        out = _rig("bus", "stats", "--channel", "cli", "--json", env=env)
        st = json.loads(out.stdout)
        assert (st["bitrate"], st["frames"], st["per_id"]) == (500_000, 5, {"0x181": 5})
        assert st["delivery"] == delivery
        table = _rig("bus", "stats", "--channel", "cli", env=env).stdout
        assert "0x181" in table and "bus load" in table
        assert ("node to node" in table) == (delivery == "direct")
    finally:
        server.terminate()
        server.wait(10)
    assert not (tmp_path / "rt" / "cli.sock").exists()
    assert not (tmp_path / "rt" / "cli.bus").exists()  # direct delivery's files go with it


def test_budget_calls_the_protocol_budget(monkeypatch, capsys):
    calls = []

    class Budget:
        def format(self) -> str:
            return "BUDGET TABLE"

    def fake(**kwargs):
        calls.append(kwargs)
        return Budget()

    monkeypatch.setattr("rig.protocol.budget.bus_budget", fake)
    parser = argparse.ArgumentParser()
    bus_cli.add_parser(parser.add_subparsers())
    args = parser.parse_args(["bus", "budget", "--bitrate", "500000", "--fd",
                              "--data-bitrate", "2000000"])
    assert bus_cli.run(args) == 0
    assert calls == [dict(bitrate=500_000, fd=True, data_bitrate=2_000_000)]
    assert "BUDGET TABLE" in capsys.readouterr().out
