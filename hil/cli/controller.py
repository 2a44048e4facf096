"""``hil controller``: run the controller firmware node on a CAN bus."""

from __future__ import annotations

from ..bus.config import add_bus_arguments
from ..nodes.controller import ControllerNode, ControllerNodeConfig
from ..nodes.runner import add_node_arguments, common_config, run_node
from ..scenario import load_scenario
from ..telemetry import add_telemetry_arguments
from .common import add_scenario_argument, at_least_one


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "controller", help="run the controller firmware node on a CAN bus",
        description="Run the adaptive fuzzy controller firmware at the control rate: read sensor frames, send "
                    "valve commands. Runs alone against any bus, e.g. against a real servo valve.")
    add_scenario_argument(p)
    add_bus_arguments(p)
    add_node_arguments(p)
    p.add_argument("--no-compensation", action="store_true", help="run without the fuzzy dead-zone compensation")
    p.add_argument("--stale-after", type=at_least_one, default=4, metavar="N",
                   help="go to the fail-safe output after N control periods without a valid sensor frame (default 4)")
    add_telemetry_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    cfg = ControllerNodeConfig(**common_config(args, load_scenario(args.scenario)),
                               compensation=False if args.no_compensation else None,
                               stale_after_periods=args.stale_after)
    return run_node("controller", args, lambda port, tel: ControllerNode(cfg, port, tel))
