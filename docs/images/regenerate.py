"""Regenerate the README's screenshots of ``rig view``: ``python docs/images/regenerate.py``.

Records a 4 s ``rig run`` of each device with its paper's law and one of the
hydraulic board under ``pi``, then renders with the real Rerun viewer, headless
(software Vulkan; apt package mesa-vulkan-drivers):
``view-<device>.png`` per device, ``view-hydraulic-internals.png`` and
``view-compare.png`` (``rig view a.mcap b.mcap``: the paper's law vs PI).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

from PIL import Image

OUT = Path(__file__).resolve().parent
DEVICES = ("hydraulic", "gyro", "electrostatic")


def record(tmp: Path, device: str, *extra: str) -> Path:
    out = tmp / "-".join((device, *extra)).replace("--", "")
    out.mkdir()
    for attempt in range(3):  # a run on a busy machine may fail to start its bus in time: again
        done = subprocess.run(["rig", "run", device, "--duration", "4", "--out", str(out), *extra],
                              stdout=subprocess.DEVNULL)
        if done.returncode == 0:
            return next(out.glob("*.mcap"))
        for f in out.glob("*.mcap"):
            f.unlink()
    raise SystemExit(f"rig run {device} {' '.join(extra)} failed 3 times")


def shot(png: Path, *args: str) -> None:
    subprocess.run(["rig", "view", *args, "--screenshot", str(png)], check=True)
    with Image.open(png) as img:  # the window's size, whatever the display's pixel ratio
        img.convert("RGB").resize((1600, 1000), Image.LANCZOS).save(png, optimize=True)


def main() -> int:
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        runs = {dev: record(tmp, dev) for dev in DEVICES}
        pi = record(tmp, "hydraulic", "--controller", "pi")
        for dev, mcap in runs.items():
            shot(OUT / f"view-{dev}.png", str(mcap))
        shot(OUT / "view-hydraulic-internals.png", str(runs["hydraulic"]), "--tab", "hydraulic internals")
        shot(OUT / "view-compare.png", str(runs["hydraulic"]), str(pi))
    return 0


if __name__ == "__main__":
    sys.exit(main())
