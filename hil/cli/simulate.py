"""``hil simulate``: plant and firmware in one process, lockstep, as fast as possible."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import HilError
from ..metrics import compute_metrics, format_table
from ..scenario import load_scenario
from ..simulate import run_in_process, run_label
from ..telemetry import add_telemetry_arguments, telemetry_from_args
from ..telemetry.blueprint import CONTROLLER, CONTROLLER_MAIN, PLANT, PLANT_PHYSICS
from ..verdict import TRACKING, add_verdict_arguments, conclude, parse_checks, tracking_figures
from . import add_parser
from .common import Progress, add_law_argument, add_scenario_argument, numbered_path


def add_subparser(subparsers) -> None:
    p = add_parser(
        subparsers, "simulate",
        description="Run plant and controller firmware in one process, in lockstep, as fast as the CPU "
                    "allows, and print the tracking metrics.")
    add_scenario_argument(p, multiple=True)
    add_law_argument(p, multiple=True)
    p.add_argument("--export", type=Path, metavar="RUN.csv",
                   help="write one row per control step (t, x, x_d, u, d_hat, d, ...)")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write the paper's four panels as PNG")
    add_telemetry_arguments(p, default_off=True)
    add_verdict_arguments(p, TRACKING)
    p.set_defaults(func=run)


def _telemetry_hook(tel):
    """An on_step callback logging the run under the same entities as the two HIL nodes."""
    plant = tel.group(PLANT, PLANT_PHYSICS)
    controller = tel.group(CONTROLLER, CONTROLLER_MAIN)

    def on_step(k, row):
        t, x, x_d, u, d_hat, d, u_hat, e, v, a, ps, pl = row
        ns = round(t * 1e9)
        plant.append(ns, (x, v, a, u, d, ps, pl))
        controller.append(ns, (x_d, u, u_hat, d_hat, e, x - x_d))

    return on_step


def run(args: argparse.Namespace) -> int:
    checks = parse_checks(args, TRACKING)  # a check that cannot be made fails before any run
    scenarios = [load_scenario(ref) for ref in (args.scenario or ["paper-constant"])]
    laws = list(dict.fromkeys(args.law)) if args.law else [None]  # None: the scenario's own law
    runs = len(scenarios) * len(laws)
    # Telemetry only where asked for: one run, one recording (several would overwrite each other).
    tel = None
    if args.rerun and any(spec != "off" for spec in args.rerun):
        if runs > 1:
            raise HilError("--rerun records one run: give a single --scenario and a single --law")
        tel = telemetry_from_args("simulate", args)
    results = []
    for scenario in scenarios:
        records = []
        for law in laws:
            label = run_label(scenario, law or scenario.spec.controller.law)
            # a bar only for runs long enough to wait for
            progress = Progress(label, enabled=(args.duration or scenario.spec.run.duration_s) >= 20.0)
            try:
                record = run_in_process(scenario, args.duration, law=law, progress=progress,
                                        on_step=_telemetry_hook(tel) if tel is not None else None)
                if tel is not None and getattr(tel, "session", None) is not None:
                    tel.session.hold()  # `--rerun serve`: the web viewer stays up until Ctrl-C
            finally:
                progress.close()
                if tel is not None:
                    tel.close()
            records.append(record)
            results.append(compute_metrics(record, scenario.trajectory().period_s))
        several = runs > 1
        if args.export:
            for r in records:
                path = r.write_csv(numbered_path(args.export, r.label, several))
                print(f"wrote {path}")
        if args.plots:
            from ..plots import write_plots  # matplotlib only when figures are asked for

            for path in write_plots(records, args.plots, name=scenario.name):
                print(f"wrote {path}")
    print(format_table(results))
    return conclude(args, checks, {m.label: tracking_figures(m) for m in results})
