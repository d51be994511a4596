"""``rig``: the hilrig command line.

Each subcommand is a module of this package with ``add_parser(subparsers)``
(which adds its parser) and ``run(args) -> int``.  Errors of the rig print as
``error: ...`` with exit code 1 (2 for usage); a traceback only with --debug.
"""

from __future__ import annotations

import os
import signal


def _interrupted_early(signum: int, _frame: object) -> None:
    """Ctrl-C before :func:`main` took over: nothing is started yet, so leave without a traceback."""
    os.write(2, b"interrupted\n")
    os._exit(128 + signum)


signal.signal(signal.SIGINT, _interrupted_early)  # first thing: start-up imports take a while

import sys

from rig.lean import keep_mf4_out

# every subcommand of the rig's own CLI but export (rig.lean); code importing this module is left alone
_words = [w for w in sys.argv[1:3] if not w.startswith("-")]
if os.path.basename(sys.argv[0]) in ("rig", "main.py") and _words[:1] != ["export"]:
    keep_mf4_out()

import argparse
import importlib
import threading
from typing import Sequence

from rig.errors import ConfigError, RigError

SUBCOMMANDS = ("run", "device", "control", "record", "replay", "export", "view", "reproduce",
               "bus", "sync", "campaign", "bench", "tune", "sweep")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rig",
        description="hilrig: hardware-in-the-loop test rig over CAN. Run a controller against an "
                    "emulated device, record every frame to MCAP, view it in Rerun, replay it.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(f"rig.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"rig.cli.{name}":
                continue  # subcommand not built in this version
            raise
        p = module.add_parser(sub)
        p.set_defaults(_run=module.run)
        if not any(a.dest == "debug" for a in p._actions):
            p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                           help="show tracebacks on errors")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from rig.realtime import interrupts

    args: argparse.Namespace | None = None
    owner = threading.current_thread() is threading.main_thread()
    interrupts.taken.clear()  # a command's own: an earlier call's Ctrl-C is not this one's
    previous = signal.signal(signal.SIGINT, interrupts.handler) if owner else None
    try:  # from here on a Ctrl-C is caught below
        args = build_parser().parse_args(argv)
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        if owner:
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C cannot cut the goodbye short
        print("interrupted", file=sys.stderr)
        return 130
    except (RigError, OSError) as exc:
        if getattr(args, "debug", False):
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, ConfigError) else 1
    except Exception as exc:  # a bug: say so in one line, the traceback with --debug
        if getattr(args, "debug", False):
            raise
        print(f"error: internal error {type(exc).__name__}: {exc} (run with --debug for the "
              f"traceback)", file=sys.stderr)
        return 1
    finally:
        interrupts.taken.clear()  # nothing of this command's carries over to code that calls it again
        if owner and previous is not None:
            signal.signal(signal.SIGINT, previous)  # under ``python -m``: the quiet early exit


if __name__ == "__main__":
    sys.exit(main())
