"""The ``hil`` command line. One module per subcommand, each with ``add_subparser(subparsers)``.

A user sees ``error: <message>`` and exit status 1 for anything they can cause; a traceback only
with ``--debug``. Ctrl-C exits with status 130 after the subcommand has cleaned up.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys

from .. import __version__
from ..errors import HilError
from . import controller, demo, faults, plant, report, simulate, sweep

SUBCOMMANDS = [simulate, sweep, demo, plant, controller, report, faults]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil", description="Hardware-in-the-loop CAN-bus emulator of an electrohydraulic servo.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    sub = parser.add_subparsers(title="subcommands", dest="subcommand", metavar="SUBCOMMAND")
    sub.required = True
    for module in SUBCOMMANDS:
        module.add_subparser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    # Ctrl-C stops the command the same way however it was started: a shell that starts it in the
    # background hands it SIGINT ignored, and the nodes of `hil demo` install their own handlers.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except HilError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        if args.debug:
            raise
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: say so briefly unless --debug
        if args.debug:
            raise
        print(f"error: {type(exc).__name__}: {exc} (run with --debug for the traceback)", file=sys.stderr)
        return 1
