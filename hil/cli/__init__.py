"""The ``hil`` command line. One module per subcommand, each with ``add_subparser(subparsers)``.

A user sees ``error: <message>`` and exit status 1 for anything they can cause; a traceback only
with ``--debug``. Exit codes: 0 ok, 1 error, 2 usage (argparse's, or a ``--fail-if`` that cannot
be checked), 3 a verdict failed (:mod:`hil.verdict`), 130 interrupted (Ctrl-C, after the
subcommand has cleaned up).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys

from .. import __version__
from ..errors import HilError
from ..verdict import EXIT_ERROR, EXIT_INTERRUPTED, EXIT_USAGE, VerdictError

#: subcommand -> its one-line help. The module hil.cli.<name> is imported only when the subcommand
#: runs (or for its own --help), so a command loads what it needs and nothing else.
SUBCOMMANDS = {
    "simulate": "run a scenario in one process (no bus), deterministically",
    "sweep": "run a parameter grid or Monte Carlo sweep of closed loops, all laws side by side",
    "demo": "run plant and controller as two processes talking over CAN",
    "plant": "run the plant emulator node on a CAN bus",
    "controller": "run the controller firmware node on a CAN bus",
    "report": "regenerate figures and metrics from a .rrd recording",
    "faults": "run the fault matrix: each fault, the expected reaction, what happened",
    "replay": "re-run the firmware on a recorded CAN trace and compare its commands, or play a trace onto a bus",
    "codegen": "write the C for real firmware: the DBC's pack/unpack code, the E2E routine, the DBC",
}


def add_parser(subparsers, name: str, **kwargs) -> argparse.ArgumentParser:
    """A subcommand module's parser, with its help line from :data:`SUBCOMMANDS`."""
    return subparsers.add_parser(name, help=SUBCOMMANDS[name], **kwargs)


def _chosen(argv: list[str]) -> str | None:
    """The subcommand named on the command line (the first word that is not a top-level option)."""
    for word in argv:
        if not word.startswith("-"):
            return word if word in SUBCOMMANDS else None
    return None


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; only the chosen subcommand's module is imported (all of them with ``argv=None``)."""
    parser = argparse.ArgumentParser(
        prog="hil", description="Hardware-in-the-loop CAN-bus emulator of an electrohydraulic servo.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    sub = parser.add_subparsers(title="subcommands", dest="subcommand", metavar="SUBCOMMAND")
    sub.required = True
    chosen = _chosen(argv) if argv is not None else None
    for name in SUBCOMMANDS:
        if argv is None or name == chosen:
            importlib.import_module(f"{__name__}.{name}").add_subparser(sub)
        else:
            add_parser(sub, name)  # listed in `hil --help`; built when chosen
    return parser


def main(argv: list[str] | None = None) -> int:
    # Ctrl-C stops the command the same way however it was started: a shell that starts it in the
    # background hands it SIGINT ignored, and the nodes of `hil demo` install their own handlers.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except VerdictError as exc:  # a check that cannot be made: a usage error, like argparse's
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except HilError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        if args.debug:
            raise
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:  # a bug: say so briefly unless --debug
        if args.debug:
            raise
        print(f"error: {type(exc).__name__}: {exc} (run with --debug for the traceback)", file=sys.stderr)
        return EXIT_ERROR
