"""``rig sweep DEVICE --controller NAME``: stepped-sine closed-loop Bode in lockstep through the frames."""

from __future__ import annotations

import argparse
from pathlib import Path

from rig.cli import common


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("sweep", help="measured closed-loop frequency response (Bode) in lockstep",
                       description="A stepped sine through the real frames in lockstep: magnitude, "
                                   "phase and -3 dB bandwidth, beside the linearised loop for pi.")
    common.add_device_argument(p)
    p.add_argument("--controller", default="pi")
    p.add_argument("--gains", type=Path, help="a gains file of `rig tune`")
    p.add_argument("--freqs", type=float, nargs="+", default=[0.5, 1, 2, 3, 4, 5, 6, 8], help="Hz")
    p.add_argument("--friction", type=float, default=0.0, help="Coulomb friction, N (default 0)")
    return p


def run(args: argparse.Namespace) -> int:
    from controllers.hydraulic import PAPER_GAINS
    from rig.errors import ConfigError
    from rig.sim.reproduce import format_table
    from rig.sim.sweep import frequency_response, linearised_response
    from rig.sim.tune import load_gains

    if args.device != "hydraulic":
        raise ConfigError(f"rig sweep measures the servo valve board only (position in m), not {args.device}")
    gains = {}
    if args.gains:
        g = load_gains(args.gains)
        if (g.device, g.controller) != (args.device, args.controller):
            raise ConfigError(f"gains file {args.gains} is for {g.device} {g.controller}, "
                              f"not {args.device} {args.controller}")
        gains = g.gains
    m = frequency_response(args.device, args.controller, args.freqs, gains=gains, friction=args.friction)
    rows = [[f, db, ph] for f, db, ph in zip(m.freq, m.magnitude_db, m.phase_deg)]
    headers = ["f (Hz)", "|T| (dB)", "phase (deg)"]
    if args.controller == "pi":
        g = {**PAPER_GAINS["pi"], **gains}
        lin = linearised_response(args.freqs, g["kp"], g["ki"])
        rows = [r + [a, b] for r, a, b in zip(rows, lin.magnitude_db, lin.phase_deg)]
        headers += ["linearised dB", "linearised deg"]
        print(f"bandwidth: measured {_bw(m.bandwidth(), args.freqs)}, linearised {_bw(lin.bandwidth(), args.freqs)}")
    else:
        print(f"bandwidth: measured {_bw(m.bandwidth(), args.freqs)}")
    print(format_table(headers, rows))
    return 0


def _bw(hz: float, freqs: list[float]) -> str:
    return f"{hz:.2f} Hz" if hz == hz else f"above {max(freqs):g} Hz (|T| never fell to -3 dB; add --freqs)"
