"""Soak: the whole rig at 1 kHz with the three devices on one embedded bus.

Frames on the bus vs recorded (equal), deadline misses per device, RSS of every
process at start and end.  ``python bench/bench_soak.py --seconds 600 --check`` is the
issue's 10 minutes, exit 1 when a goal is not met.  Goals: frames on the bus equal frames
recorded; RSS growth at most 20 MB per process.  A short run (``rig bench soak --short``: 5 s)
prints the same table and goals but measures the warm-up (the devices' timing rings filling),
so only ``--check`` makes a missed goal an exit code.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from rig.bus.embedded.client import stats  # noqa: E402
from rig.errors import BusError  # noqa: E402
from rig.realtime.processes import Child, rig_argv  # noqa: E402
from rig.registry import DEVICES  # noqa: E402

GROWTH_MB = 20.0


def rss_mb(child: Child) -> float:
    return psutil.Process(child.pid).memory_info().rss / 2**20


def wait_until(ready: Callable[[], bool], child: Child, what: str, timeout: float = 60.0) -> None:
    """Wait for a readiness signal of ``child``; fail when it dies or after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not ready():
        if not child.alive():
            raise SystemExit(f"soak: {child.name} died before {what}: {child.why()}\n{child.tail()}")
        if time.monotonic() > deadline:
            raise SystemExit(f"soak: no {what} within {timeout:.0f} s")
        time.sleep(0.05)


def bus_answers(channel: str) -> bool:
    try:
        stats(channel, timeout=1.0)
    except BusError:
        return False
    return True


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--check", action="store_true", help="exit 1 when a goal is not met")
    a = ap.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))  # `kill PID`: the finally stops the parts
    tmp = Path(tempfile.mkdtemp(prefix="hilrig-soak-"))
    chan = f"soak{os.getpid()}"
    flags = ["--channel", chan]
    kids: list[Child] = []

    def start(name: str, *args: str, stdin: bool = False) -> Child:
        kids.append(Child(name, rig_argv(*args), tmp / f"{name}.log", stdin_pipe=stdin).start())
        return kids[-1]
    try:
        # Three boards at 1 kHz ask for about 2.2 cores here (measured: load 5-9 on 2 cores): with
        # SCHED_FIFO the loop's processes starved the recorder (1.57 of 3.64 M frames recorded);
        # under the fair scheduler everything degrades together and the recorder keeps up.
        server = start("bus", "bus", "serve", *flags, "--realtime", "off")
        wait_until(lambda: bus_answers(chan), server, "bus server")
        rec = start("recorder", "record", *flags, "--out", str(tmp / "soak.mcap"), "--devices",
                    ",".join(DEVICES), "--report", str(tmp / "recorder.json"), "--quiet", "--events-stdin",
                    stdin=True)
        # the recorder opens the bus before it creates its file: then it hears every frame
        wait_until((tmp / "soak.mcap").exists, rec, "recording file")
        for d in DEVICES:
            start(f"device-{d}", "device", d, *flags, "--quiet", "--realtime", "off",
                  "--report", str(tmp / f"device-{d}.json"))
        for d in DEVICES:
            start(f"control-{d}", "control", d, *flags, "--quiet", "--realtime", "off",
                  "--duration", str(a.seconds), "--report", str(tmp / f"control-{d}.json"))
        time.sleep(min(5.0, a.seconds / 4))
        rss0 = {c.name: rss_mb(c) for c in kids}
        for c in kids:
            if c.name.startswith("control"):
                c.wait(a.seconds + 30)
        rss1 = {c.name: rss_mb(c) for c in kids if c.alive()}
        for c in kids:
            if c.name.startswith("device"):
                c.stop()
        time.sleep(0.3)
        on_bus = stats(chan, timeout=2.0)["frames"]
        rec.tell({"kind": "stop", "source": "soak", "text": "end"})
        rec.close_stdin()
        rec.wait(15)
    finally:
        for c in reversed(kids):
            c.stop()
    recorded = json.loads((tmp / "recorder.json").read_text())["frames_written"]
    print(f"soak {a.seconds:g} s, three devices on one bus: frames on the bus {on_bus}, recorded {recorded}"
          f" ({'equal' if on_bus == recorded else 'NOT EQUAL'})")
    for d in DEVICES:
        r = json.loads((tmp / f"device-{d}.json").read_text())
        print(f"  {d}: ticks {r['timing']['ticks']}, deadline misses {r['counters']['deadline_misses']}, "
              f"watchdog trips {r['counters']['watchdog_trips']}, lateness p99 {r['timing']['late_p99_us']:.0f} us")
    worst = 0.0
    for name, mb in rss0.items():
        end = rss1.get(name)
        grow = (end - mb) if end is not None else float("nan")
        worst = max(worst, grow) if end is not None else worst
        print(f"  RSS {name:22s} start {mb:6.1f} MB  end {end if end is not None else float('nan'):6.1f} MB")
    goals = {"frames on the bus == recorded": on_bus == recorded,
             f"max RSS growth {worst:.1f} MB <= {GROWTH_MB:g} MB": worst <= GROWTH_MB}
    print("goals: " + ", ".join(f"{g} {'met' if v else 'NOT met'}" for g, v in goals.items())
          + ("" if a.check else " (not checked: --check)"))
    return 1 if a.check and not all(goals.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
