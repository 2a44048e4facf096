"""``hil plant``: run the plant emulator node on a CAN bus."""

from __future__ import annotations

from ..bus.config import add_bus_arguments
from ..nodes.plant import PlantNode, PlantNodeConfig
from ..nodes.runner import add_node_arguments, common_config, run_node
from ..scenario import load_scenario
from ..telemetry import add_telemetry_arguments
from .common import add_scenario_argument, at_least_one, positive_float


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "plant", help="run the plant emulator node on a CAN bus",
        description="Integrate the servo model at the plant rate, publish sensor frames and apply the valve "
                    "commands received on the bus. Runs alone against any bus, e.g. with firmware on real hardware.")
    add_scenario_argument(p)
    add_bus_arguments(p)
    add_node_arguments(p)
    p.add_argument("--watchdog-periods", type=at_least_one, default=4, metavar="N",
                   help="close the valve (0 V) after N control periods without a valid command (default 4)")
    p.add_argument("--command-wait", type=positive_float, default=None, metavar="S",
                   help="real time: how long a control-boundary step waits for its command before it counts a "
                        "deadline miss (default: the plant period less 0.15 ms to integrate, 0.0011 at 800 Hz)")
    add_telemetry_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    cfg = PlantNodeConfig(**common_config(args, load_scenario(args.scenario)),
                          watchdog_periods=args.watchdog_periods, command_wait_s=args.command_wait)
    return run_node("plant", args, lambda port, tel: PlantNode(cfg, port, tel))
