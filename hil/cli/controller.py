"""``hil controller``: run the controller firmware node on a CAN bus."""

from __future__ import annotations

from pathlib import Path

from ..bus.args import add_bus_arguments
from ..nodes.controller import ControllerNode, ControllerNodeConfig
from ..nodes.runner import add_node_arguments, common_config, run_node
from ..nodes.timing_models import TRIGGERS
from ..scenario import load_scenario
from ..telemetry import add_telemetry_arguments
from ..verdict import CONTROLLER, add_verdict_arguments, parse_checks
from . import add_parser
from .common import add_law_argument, add_scenario_argument, at_least_one, milliseconds


def add_trigger_arguments(p) -> None:
    """The firmware's timing options, shared with ``hil demo``."""
    p.add_argument("--trigger", choices=TRIGGERS, default="sample",
                   help="sample: run the law when every second sensor frame arrives (synchronised to the bus, "
                        "the default); timer: on a 400 Hz timer of its own, with the newest sample")
    p.add_argument("--max-sample-age", type=milliseconds, default=None, metavar="MS",
                   help="a period uses the newest sample only if it arrived at most MS before the period began "
                        "(timer) or before the law runs (sample); otherwise it holds the last sample and counts as "
                        "stale (default: one sensor cycle + 0.25 ms)")
    p.add_argument("--trigger-timeout", type=milliseconds, default=0.5e-3, metavar="MS",
                   help="sample: a period whose trigger frame is MS overdue runs with the held sample, so the "
                        "valve still gets its command on time (default 0.5)")


def add_subparser(subparsers) -> None:
    p = add_parser(
        subparsers, "controller",
        description="Run the adaptive fuzzy controller firmware at the control rate on its own clock: read sensor "
                    "frames, send valve commands. Runs alone against any bus, e.g. against a real servo valve. "
                    "The reference trajectory starts when the firmware enters Running, with its first valid sample.")
    add_scenario_argument(p)
    add_bus_arguments(p)
    add_node_arguments(p, "controller")
    add_trigger_arguments(p)
    add_law_argument(p)
    p.add_argument("--stale-after", type=at_least_one, default=4, metavar="N",
                   help="go to the fail-safe output after N control periods without a valid sensor frame (default 4)")
    p.add_argument("--export", type=Path, metavar="CTRL.csv",
                   help="write the firmware's own view, one row per control period: t, x, x_d, u, u_hat, d_hat, e "
                        "(t the reference time, x from the sample used)")
    add_telemetry_arguments(p)
    add_verdict_arguments(p, CONTROLLER)
    p.set_defaults(func=run)


def controller_timing_config(args) -> dict:
    return dict(trigger=args.trigger, max_sample_age_s=args.max_sample_age, trigger_timeout_s=args.trigger_timeout)


def run(args) -> int:
    args.checks = parse_checks(args, CONTROLLER)  # a check that cannot be made fails before the run
    cfg = ControllerNodeConfig(**common_config(args, load_scenario(args.scenario)), **controller_timing_config(args),
                               law=args.law,
                               stale_after_periods=args.stale_after)
    return run_node("controller", args, lambda port, tel: ControllerNode(cfg, port, tel))
