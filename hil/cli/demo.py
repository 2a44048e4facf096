"""``hil demo``: plant and controller firmware as two processes on a CAN bus, with a summary."""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

from ..bus.args import add_bus_arguments, bus_config_from_args
from ..demo import DemoOptions, run_demo
from ..errors import HilError, NodeFailure
from ..metrics import compute_metrics, format_table
from ..scenario import load_scenario
from ..summary import format_summary
from ..telemetry import TelemetrySession, add_telemetry_arguments
from ..verdict import TIMING, TRACKING, add_verdict_arguments, conclude, parse_checks, timing_figures, tracking_figures
from . import add_parser
from .common import add_law_argument, add_scenario_argument
from .controller import add_trigger_arguments
from .plant import add_timing_arguments, plant_timing_config


def add_subparser(subparsers) -> None:
    p = add_parser(
        subparsers, "demo",
        description="Start the plant emulator and the controller firmware as separate processes on a fresh "
                    "channel of the bus, run the scenario, stop both cleanly and print a summary.")
    add_scenario_argument(p)
    add_bus_arguments(p)
    p.add_argument("--lockstep", action="store_true",
                   help="the plant sends a sample per control period and waits for its command before integrating "
                        "on: deterministic, as fast as the bus allows")
    add_trigger_arguments(p)
    add_timing_arguments(p)
    add_law_argument(p)
    p.add_argument("--export", type=Path, metavar="RUN.csv", help="write the same CSV columns as hil simulate")
    p.add_argument("--can-log", type=Path, metavar="PATH",
                   help="record every frame on the bus; format from the extension (.blf, .asc, .log, .csv)")
    p.add_argument("--realtime-priority", action="store_true", help="try SCHED_FIFO in both nodes (when permitted)")
    p.add_argument("--fault", action="append", metavar="SPEC",
                   help="inject a fault, repeatable: into the frames of a message (KIND:TARGET[:K=V,...][@T0-T1], "
                        "given to the node that sends it) or into a node process (kill:NODE@T, stop:NODE@T:MS, "
                        "restart:NODE@T); the kinds are in docs/faults.md")
    p.add_argument("--pin", action="store_true",
                   help="run each node's loop on a CPU of its own (the first two this process may use): measured "
                        "here, it lowers the real-time latency (docs/benchmarks.md)")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write the paper's four panels as PNG")
    p.add_argument("--summary-dir", type=Path, metavar="DIR",
                   help="keep both nodes' summaries and step logs here (plant.json, controller.json, plant.npz, "
                        "controller.npz); by default they go to a temporary directory that is removed")
    add_telemetry_arguments(p)
    add_verdict_arguments(p, TRACKING + TIMING)
    p.set_defaults(func=run)


def split_faults(texts: list[str], lockstep: bool, dbc: Path | None = None) -> tuple[list[str], list[str], list]:
    """``--fault`` specs by who applies them: the plant's and the controller's args, and the process faults."""
    from ..bus.codec import load_database
    from ..bus.faults import parse_fault

    db = load_database(dbc)
    plant, controller, process = [], [], []
    for text in texts:
        spec = parse_fault(text, db)
        if spec.is_process:
            if lockstep:
                raise HilError(f"--fault {text!r}: process faults need real time (in lockstep the plant would wait "
                               "for a command that cannot come): leave out --lockstep")
            process.append(spec)
        else:
            (plant if spec.sender == "Plant" else controller).extend(["--fault", text])
    return plant, controller, process


def _print_results(res, opts, args, scenario, duration) -> dict:
    """Print the summary and the table; the run's figures (hil.verdict)."""
    print(format_summary(res, opts))
    if args.summary_dir:
        print(f"node summaries and step logs in {args.summary_dir}")
    figures = dict.fromkeys(TRACKING, math.nan)
    figures.update(timing_figures(res.summaries.get("plant"), res.summaries.get("controller")))
    if res.record is not None and len(res.record):
        period = scenario.trajectory().period_s
        if period is not None and duration > period:
            metrics = compute_metrics(res.record, period)
            print(format_table([metrics]))
            figures.update(tracking_figures(metrics))
        if args.export:
            print(f"wrote {res.record.write_csv(args.export)}")
        if args.plots:
            from ..plots import write_plots

            for path in write_plots([res.record], args.plots, name=f"{scenario.name}-demo"):
                print(f"wrote {path}")
    return figures


class _Bar:
    """The run's progress on a terminal: sim seconds in real time; wall seconds in lockstep, where
    the nodes run as fast as the bus allows."""

    def __init__(self, duration: float, lockstep: bool) -> None:
        from tqdm import tqdm

        self._bar = tqdm(total=None if lockstep else round(duration, 1), desc="hil demo", unit="s", leave=False,
                         bar_format="{desc}: {n:.1f} s wall" if lockstep else
                         "{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} s")

    def __call__(self, elapsed: float) -> None:
        total = self._bar.total
        self._bar.n = elapsed if total is None else min(elapsed, total)
        self._bar.refresh()

    def close(self) -> None:
        self._bar.close()


def _progress_bar(duration: float, lockstep: bool):
    return _Bar(duration, lockstep) if sys.stderr.isatty() else None


def run(args) -> int:
    checks = parse_checks(args, TRACKING + TIMING)  # a check that cannot be made fails before the run
    scenario = load_scenario(args.scenario)
    bus = bus_config_from_args(args)
    duration = args.duration or scenario.spec.run.duration_s
    plant_timing_config(args)  # a refused combination fails before anything starts
    plant_args = ["--latency", repr(args.latency * 1e3), "--miss-tolerance", repr(args.miss_tolerance * 1e3)]
    if args.latency_budget is not None:
        plant_args += ["--latency-budget", repr(args.latency_budget * 1e3)]
    controller_args = ["--trigger", args.trigger, "--trigger-timeout", repr(args.trigger_timeout * 1e3)]
    plant_faults, controller_faults, process_faults = split_faults(args.fault or [], args.lockstep, args.dbc)
    plant_args += plant_faults
    controller_args += controller_faults
    if args.max_sample_age is not None:
        controller_args += ["--max-sample-age", repr(args.max_sample_age * 1e3)]
    with TelemetrySession(args.rerun) as session:
        opts = DemoOptions(scenario=scenario, scenario_ref=args.scenario, duration_s=duration, bus=bus,
                           allow_network=args.allow_network, lockstep=args.lockstep,
                           law=args.law, dbc=args.dbc, realtime_priority=args.realtime_priority,
                           pin=args.pin,
                           can_log=args.can_log, telemetry_args=session.child_args(),
                           run_dir=args.summary_dir, extra_plant_args=plant_args,
                           extra_controller_args=controller_args, process_faults=process_faults)
        bar = _progress_bar(duration, args.lockstep)
        try:
            res = run_demo(dataclasses.replace(opts, progress=bar))
        finally:
            if bar is not None:
                bar.close()
        figures = _print_results(res, opts, args, scenario, duration)
        if not res.interrupted:
            session.hold()  # `--rerun serve`: the web viewer stays up until Ctrl-C
    if res.interrupted:
        raise KeyboardInterrupt
    if res.failures:
        raise NodeFailure("; ".join(res.failures))
    return conclude(args, checks, {"demo": figures})
