"""``hil simulate``: plant and firmware in one process, lockstep, as fast as possible."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..metrics import compute_metrics, format_table
from ..plots import write_plots
from ..scenario import load_scenario
from ..simulate import run_in_process
from .common import Progress, add_scenario_argument, numbered_path


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="run a scenario in one process (no bus), deterministically",
        description="Run plant and controller firmware in one process, in lockstep, as fast as the CPU "
                    "allows, and print the tracking metrics.")
    add_scenario_argument(p, multiple=True)
    p.add_argument("--no-compensation", action="store_true",
                   help="run without the fuzzy dead-zone compensation (d_hat = 0)")
    p.add_argument("--baseline", action="store_true",
                   help="also run each scenario without compensation, side by side")
    p.add_argument("--export", type=Path, metavar="RUN.csv",
                   help="write one row per control step (t, x, x_d, u, d_hat, d, ...)")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write the paper's four panels as PNG")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    scenarios = [load_scenario(ref) for ref in (args.scenario or ["paper-constant"])]
    modes = [not args.no_compensation] + ([False] if args.baseline and not args.no_compensation else [])
    results = []
    for scenario in scenarios:
        records = []
        for compensation in modes:
            label = scenario.name + ("" if compensation else " (no compensation)")
            progress = Progress(label, args.duration or scenario.spec.run.duration_s)
            try:
                record = run_in_process(scenario, args.duration, compensation=compensation, progress=progress)
            finally:
                progress.close()
            records.append(record)
            results.append(compute_metrics(record, scenario.trajectory().period_s))
        several = len(scenarios) * len(modes) > 1
        if args.export:
            for r in records:
                path = r.write_csv(numbered_path(args.export, r.label, several))
                print(f"wrote {path}")
        if args.plots:
            for path in write_plots(records, args.plots, name=scenario.name):
                print(f"wrote {path}")
    print(format_table(results))
    return 0
