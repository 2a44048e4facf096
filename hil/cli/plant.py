"""``hil plant``: run the plant emulator node on a CAN bus."""

from __future__ import annotations

from ..bus.args import add_bus_arguments
from ..errors import HilError
from ..nodes.plant import PlantNode, PlantNodeConfig
from ..nodes.runner import add_node_arguments, common_config, run_node
from ..scenario import load_scenario
from ..telemetry import add_telemetry_arguments
from . import add_parser
from .common import add_scenario_argument, at_least_one, milliseconds


def add_timing_arguments(p) -> None:
    """The plant's timing options, shared with ``hil demo``."""
    p.add_argument("--latency", type=milliseconds, default=0.0, metavar="MS",
                   help="lockstep: each command takes effect MS after the sample it answers, inside the plant "
                        "step (a model of transport and compute delay; default 0, as hil simulate)")
    p.add_argument("--miss-tolerance", type=milliseconds, default=1e-3, metavar="MS",
                   help="a deadline miss is a control period that brought no new command: a gap between "
                        "commands of more than one control period plus MS (default 1)")
    p.add_argument("--latency-budget", type=milliseconds, default=None, metavar="MS",
                   help="count commands whose sensor-to-command latency exceeds MS (default: one control period)")


def add_subparser(subparsers) -> None:
    p = add_parser(
        subparsers, "plant",
        description="Integrate the servo model at the plant rate on the plant's own clock, publish sensor frames "
                    "and apply each valve command from the moment it arrives. Runs alone against any bus, e.g. with "
                    "firmware on real hardware.")
    add_scenario_argument(p)
    add_bus_arguments(p)
    add_node_arguments(p, "plant")
    p.add_argument("--watchdog-periods", type=at_least_one, default=4, metavar="N",
                   help="close the valve (0 V) after N control periods without a valid command (default 4)")
    add_timing_arguments(p)
    add_telemetry_arguments(p)
    p.set_defaults(func=run)


def plant_timing_config(args) -> dict:
    if args.latency and not args.lockstep:
        raise HilError("--latency models the delay in lockstep; in real time the plant applies each command "
                       "when it arrives: add --lockstep, or leave --latency out")
    return dict(latency_s=args.latency, miss_tolerance_s=args.miss_tolerance, latency_budget_s=args.latency_budget)


def run(args) -> int:
    cfg = PlantNodeConfig(**common_config(args, load_scenario(args.scenario)), **plant_timing_config(args),
                          watchdog_periods=args.watchdog_periods)
    return run_node("plant", args, lambda port, tel: PlantNode(cfg, port, tel))
