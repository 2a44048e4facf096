"""``hil report``: the figures and the metrics table of a run, from its telemetry recording."""

from __future__ import annotations

from pathlib import Path

from ..metrics import compute_metrics, format_table
from ..report import record_from_recording
from ..scenario import load_scenario
from ..verdict import TRACKING, add_verdict_arguments, conclude, parse_checks, tracking_figures
from . import add_parser


def add_subparser(subparsers) -> None:
    p = add_parser(
        subparsers, "report",
        description="Read a Rerun recording of a run (hil demo, simulate, plant + controller) with Rerun's own "
                    "reader and regenerate the paper's four panels and the metrics table.")
    p.add_argument("recording", type=Path, metavar="PATH.rrd")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write the four panels as PNG")
    p.add_argument("--export", type=Path, metavar="RUN.csv", help="write the run record as CSV")
    p.add_argument("--scenario", default="paper-constant", metavar="NAME|PATH.toml",
                   help="the scenario of the run, for x_d and its period (default paper-constant)")
    add_verdict_arguments(p, TRACKING)
    p.set_defaults(func=run)


def run(args) -> int:
    checks = parse_checks(args, TRACKING)
    trajectory = load_scenario(args.scenario).trajectory()
    period = trajectory.period_s
    record = record_from_recording(args.recording, trajectory)
    if args.plots:
        from ..plots import write_plots  # matplotlib only when figures are asked for

        for path in write_plots([record], args.plots, name=args.recording.stem):
            print(f"wrote {path}")
    if args.export:
        print(f"wrote {record.write_csv(args.export)}")
    metrics = compute_metrics(record, period, label=args.recording.stem)
    print(format_table([metrics]))
    return conclude(args, checks, {metrics.label: tracking_figures(metrics)})
