"""Three boards and their three controllers share one embedded bus, each a process of its own."""

from __future__ import annotations

import json
import os

from conftest import wait_bus, wait_frames
from rig.realtime.processes import Child, rig_argv
from rig.protocol import load_protocol

DEVICES = ("hydraulic", "gyro", "electrostatic")


def test_three_devices_and_controllers_on_one_bus(tmp_path):
    channel = f"shared{os.getpid()}"
    flags = ["--channel", channel, "--bus-timing", "ideal"]
    children: list[Child] = []

    def start(name: str, *argv: str) -> Child:
        child = Child(name, rig_argv(*argv), tmp_path / f"{name}.log").start()
        children.append(child)
        return child

    try:
        wait_bus(channel, start("bus", "bus", "serve", *flags))
        devices = []
        for dev in DEVICES:
            # the test is about sharing the bus, not timing: a watchdog that a busy CI host won't trip
            devices.append(start(f"device-{dev}", "device", dev, *flags, "--report",
                                 str(tmp_path / f"d-{dev}.json"), "--watchdog-ms", "500"))
        # start the controllers one at a time, each once the one before runs: seven Python
        # processes importing at once on two cores make the first ticks miss their commands (the
        # electrostatic plate, at 100 tau/s, does not forgive a 10 % miss rate: see the closing notes)
        for dev, device in zip(DEVICES, devices):
            wait_frames(channel, load_protocol(dev).heartbeat.frame_id, 2, f"{dev} heartbeat",
                        watch=children)
        controllers = []
        for dev in DEVICES:
            controllers.append(start(f"control-{dev}", "control", dev, *flags, "--duration", "3",
                                     "--report", str(tmp_path / f"c-{dev}.json")))
            wait_frames(channel, load_protocol(dev).command.frame_id, 20, f"{dev} command",
                        watch=children[:1 + len(devices)])  # a controller ends after its 3 s
        for c in controllers:
            assert c.wait(60) == 0, c.tail()
    finally:
        for child in reversed(children):
            child.stop()
    for dev in DEVICES:
        ctl = json.loads((tmp_path / f"c-{dev}.json").read_text())
        device = json.loads((tmp_path / f"d-{dev}.json").read_text())
        assert ctl["counters"]["sensor_ok"] > 1000, dev
        # every controller took only its own board's frames: no E2E errors from the others
        assert ctl["counters"]["sensor_crc_errors"] == 0 and ctl["counters"]["bad_frames"] == 0
        assert device["counters"]["commands_ok"] > 1000 and device["counters"]["e2e_errors"] == 0, \
            (dev, device["counters"], device["events"])
        assert "NMT PRE_OPERATIONAL -> OPERATIONAL" in " ".join(device["events"])
