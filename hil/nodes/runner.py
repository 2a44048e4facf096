"""The process shell shared by ``hil plant`` and ``hil controller``.

Open the bus and the codec, build the node, optionally wait for ``hil demo``'s start signal, run,
and always leave the node summary (JSON) and the step log (.npz) behind, also after SIGTERM or
Ctrl-C, so that nothing already measured is lost.
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

try:
    import resource  # Unix
except ImportError:  # pragma: no cover - Windows
    resource = None

from ..argtypes import milliseconds, positive_float
from ..bus.args import bus_config_from_args
from ..bus.codec import Codec
from ..bus.config import open_bus
from ..bus.faults import FaultSpec, FaultyBus, parse_fault
from ..errors import HilError, NodeFailure
from ..telemetry import telemetry_from_args
from ..timing import try_realtime_priority
from .observer import observer_from_env
from .port import BusPort, StopRequested, install_stop_handlers

LOG = logging.getLogger(__name__)

READY = "ready"  # the line a child prints when its bus is open; the parent answers with the start time
NOW = "now"  # the start line that leaves the start time to the node

# How long the loop thread can wait for the GIL while another thread of the node (the telemetry
# flusher) runs Python code: CPython's default is 5 ms, two lockstep steps or four plant periods.
SWITCH_INTERVAL_S = 2e-4


def _watch_parent(parent_pid: int) -> None:
    """Stop this node when the parent that started it is gone (no orphans after a crash)."""

    def loop():
        while True:
            time.sleep(0.25)
            if os.getppid() != parent_pid:
                os.kill(os.getpid(), 15)
                return

    threading.Thread(target=loop, name="parent-watch", daemon=True).start()


def _read_start() -> float | None:
    """Announce READY, then read the start line: a clock time to start at, or NOW."""
    print(READY, flush=True)
    line = sys.stdin.readline()
    if not line:
        raise NodeFailure("the parent closed the start channel before the run began")
    if line.strip() == NOW:
        return None
    try:
        return float(line)
    except ValueError:
        raise NodeFailure(f"bad start signal from the parent: {line.strip()!r}") from None


def _write(path: Path | None, write) -> None:
    if path is None:
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write(path)
    except OSError as exc:
        raise HilError(f"cannot write {path}: {exc.strerror or exc}") from None


def node_faults(texts: list[str], codec: Codec) -> list[FaultSpec]:
    """The ``--fault`` specs this node applies; a clear error for one it cannot."""
    specs = []
    for text in texts:
        spec = parse_fault(text, codec.db)
        if spec.is_process:
            raise HilError(f"--fault {text!r}: process faults are hil demo's; a node cannot {spec.kind} itself")
        if spec.sender != codec.node:
            raise HilError(f"--fault {text!r}: {spec.message or 'the flood'} is sent by the {spec.sender.lower()}: "
                           f"give this fault to hil {spec.sender.lower()}")
        specs.append(spec)
    return specs


def pin_loop(cpu: int) -> None:
    """Run the calling thread (the node's loop) on CPU ``cpu`` only; the node's other threads
    (telemetry, Rerun's) keep every CPU."""
    try:
        os.sched_setaffinity(0, {cpu})
    except (AttributeError, OSError, ValueError) as exc:
        allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        raise HilError(f"--cpu {cpu}: cannot run the loop there ({exc}); this process may use CPUs {allowed}") from None


def common_config(args, scenario) -> dict:
    """The node-config fields both nodes take from the shared command-line options."""
    return dict(scenario=scenario, duration_s=args.duration or scenario.spec.run.duration_s,
                lockstep=args.lockstep, busy_poll=args.busy_poll, rehearse=args.rehearse,
                **({} if args.spin is None else {"spin_s": args.spin}),
                reply_timeout_s=args.reply_timeout, start_wait_s=5 * args.reply_timeout)


def run_node(kind: str, args, make_node) -> int:
    """Run one node process; ``make_node(port, telemetry)`` builds it. Returns the exit status."""
    args.bus_config = bus_config_from_args(args)  # a refused or malformed bus fails before anything opens
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    telemetry = telemetry_from_args(kind, args)
    try:
        install_stop_handlers()
        if args.parent_pid:
            _watch_parent(args.parent_pid)
        codec = Codec(kind.capitalize(), dbc_path=getattr(args, "dbc", None))
        faults = node_faults(getattr(args, "fault", None) or [], codec)  # refused before the bus opens
        bus = open_bus(args.bus_config, allow_network=args.allow_network)
        if faults:
            bus = FaultyBus(bus, faults, codec)
    except StopRequested as exc:  # before there is a node: no summary to write
        telemetry.close()
        print(f"{kind}: stopped by {exc} before the run began", file=sys.stderr)
        return 130
    port = BusPort(bus, codec)
    status, error = 0, None
    node = status_line = None
    try:
        node = make_node(port, telemetry)
        node.observer = observer_from_env(kind, node, telemetry)
        if faults:
            bus.sim_time = lambda: node.sim_time
        # What start-up made (modules, the DBC, the node) lives to the end: collect once and freeze
        # it, so that the collections during the run walk only what the run makes, and stay short.
        gc.collect()
        gc.freeze()
        if args.realtime_priority:
            try_realtime_priority()
        if args.cpu is not None:
            pin_loop(args.cpu)
        if args.sync_stdin:
            node.cfg = type(node.cfg)(**{**node.cfg.__dict__, "start_at": _read_start()})
        elif sys.stderr.isatty():  # run alone, on a terminal: a live status line
            from .status import StatusLine

            status_line = StatusLine(node, sys.stderr).start()
        node.run()
    except StopRequested as exc:
        status, error = 130, f"stopped by {exc}"
    except NodeFailure as exc:
        status, error = 1, str(exc)
    finally:
        if status_line is not None:
            status_line.stop()
        port.close()
        # before telemetry closes: an observer may count its threads
        observed = node.observer.finish() if node is not None and node.observer is not None else None
        telemetry.close()
        if node is not None:
            summary = node.summary()
            summary["exit_status"] = status
            summary["error"] = error
            summary["telemetry"] = telemetry.stats()
            if resource is not None:  # CPU of the whole process (loop, telemetry, Rerun's threads)
                usage = resource.getrusage(resource.RUSAGE_SELF)
                summary["cpu_s"] = {"user": usage.ru_utime, "system": usage.ru_stime}
            if observed is not None:
                summary["observer"] = observed
            summary["faults"] = bus.stats() if faults else []
            _write(args.summary, lambda p: p.write_text(json.dumps(summary, indent=1)))
            log = node.step_log()
            _write(args.step_log, lambda p: np.savez(p, **log))
            if getattr(args, "export", None) is not None:
                node.write_export(args.export)
                print(f"wrote {args.export}", file=sys.stderr)
    if node is not None and not args.sync_stdin:  # run alone: the summary hil demo gives of this node
        from ..summary import format_node_summary

        print(format_node_summary(kind, summary, status))
    if error and status == 1:
        raise NodeFailure(f"{kind}: {error}")
    if error:
        print(f"{kind}: {error}", file=sys.stderr)
    if status == 0 and node is not None and getattr(args, "checks", None) is not None:
        from ..verdict import conclude, controller_figures, timing_figures

        figures = controller_figures(summary) if kind == "controller" else timing_figures(summary, None)
        status = conclude(args, args.checks, {kind: figures})
    return status


LOCKSTEP_HELP = {
    "plant": "send a sample per control period and wait, by counter, for the command answering it before "
             "integrating on (deterministic, as fast as the bus allows)",
    "controller": "answer every sensor sample as it comes, at its control period's reference time, with no "
                  "clock of its own (for a lockstep plant)",
}


def add_node_arguments(p, kind: str) -> None:
    p.add_argument("--lockstep", action="store_true", help=LOCKSTEP_HELP[kind])
    p.add_argument("--realtime-priority", action="store_true",
                   help="try SCHED_FIFO for the loop (when permitted; never required)")
    p.add_argument("--cpu", type=int, default=None, metavar="N",
                   help="run the node's loop on CPU N only (its other threads keep every CPU)")
    p.add_argument("--busy-poll", action=argparse.BooleanOptionalAction, default=True,
                   help="lockstep: while waiting for the other node's frame, spin on the bus for up to 0.3 ms "
                        "before sleeping in select: a reply that comes quickly is taken at once instead of after "
                        "a wake-up of 50-100 us (default: on)")
    p.add_argument("--rehearse", action=argparse.BooleanOptionalAction, default=True,
                   help="real time: while the node spins before its next step, rehearse the step's encoding, "
                        "decoding and computation on scratch copies, so that the real step runs warm (default: on)")
    p.add_argument("--spin", type=milliseconds, default=None, metavar="MS",
                   help="real time: stop sleeping MS before the next step, period or expected frame and spin on the "
                        "clock (a sleep wakes 0.1 ms late, up to milliseconds at p99; spinning costs CPU). Default: "
                        "0.6 for the plant and a timer-triggered controller, 0 for a sample-triggered one")
    p.add_argument("--reply-timeout", type=positive_float, default=2.0, metavar="S",
                   help="lockstep: fail when the other node is silent this long (default 2); a node waits five "
                        "times that for the first frame of the other")
    p.add_argument("--fault", action="append", metavar="SPEC",
                   help="inject a fault into the frames this node sends, repeatable: KIND:TARGET[:K=V,...][@T0-T1], "
                        "e.g. drop:ValveCommand:p=0.5@2-3 or stuck:Position@4 (kinds in hil/bus/faults.py and the "
                        "docs/faults.md)")
    p.add_argument("--summary", type=Path, metavar="PATH.json", help="write the node summary (JSON) here at exit")
    p.add_argument("--step-log", type=Path, metavar="PATH.npz",
                   help="write the node's step log (its per-step arrays) here at exit")
    # Internal: `hil demo` and the tests start a node when they choose (a start time, or "now") and
    # avoid orphans.
    p.add_argument("--sync-stdin", action="store_true", help=argparse_suppress())
    p.add_argument("--parent-pid", type=int, default=0, help=argparse_suppress())


def argparse_suppress():
    import argparse

    return argparse.SUPPRESS
