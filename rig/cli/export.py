"""``rig export FILE --to OUT``: a recording's frames as .asc, .blf, .log, .csv, .trc or .mf4."""

from __future__ import annotations

import argparse
from pathlib import Path

from rig.cli import common


def _channel(text: str) -> int | str:
    return int(text) if text.isdigit() else text


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("export", help="write a recording's frames in another tool's log format",
                       description="Writes every raw frame of an MCAP recording with python-can's "
                                   "writers; the format follows the suffix of --to: .asc and .blf "
                                   "(Vector), .log (can-utils: canplayer -I), .csv, .trc (PEAK), "
                                   ".mf4 (ASAM MDF 4, asammdf; needs pip install 'hilrig[mf4]').")
    p.add_argument("path", type=Path, help="the .mcap recording")
    p.add_argument("--to", type=Path, required=True, metavar="OUT", help="the file to write")
    p.add_argument("--channel", type=_channel, default=0,
                   help="the bus channel written in the file: a number (default 0: can0 in a "
                        ".log, channel 1 in an .asc) or a name such as vcan0")
    return p


def run(args: argparse.Namespace) -> int:
    from rig.recording.export import export

    if not args.path.is_file():
        raise common.ConfigError(f"no such recording: {args.path}")
    if args.to.exists():
        raise common.ConfigError(f"{args.to} exists: choose another name or remove it")
    n = export(args.path, args.to, channel=args.channel)
    print(f"{n} frames -> {args.to}")
    return 0
