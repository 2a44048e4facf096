"""The bus options of the command line, shared by every command that opens a bus.

Two spellings of the same thing, so that a command line can be copied between this project and
python-can's own tools (``can.logger``, ``can.viewer``) or ``cantools monitor``:

- ``--bus INTERFACE[:CHANNEL]`` and ``--bus-option KEY=VALUE`` (repeatable);
- ``-i/--interface``, ``-c/--channel`` and ``--bus-kwargs KEY=VALUE ...``.

Plus ``--allow-network`` (the safety opt-in, :func:`hil.bus.config.check_safety`) and ``--dbc``,
the message catalogue: the shipped one, or a team's own with the same messages.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hil.errors import BusConfigError

from .config import INTERFACE_LOCAL_GROUP, BusConfig, check_safety, parse_bus_spec


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Destinations: ``bus``, ``interface``, ``channel``, ``bus_options`` (list), ``allow_network``
    and ``dbc``."""
    group = parser.add_argument_group("CAN bus")
    group.add_argument(
        "--bus", metavar="INTERFACE[:CHANNEL]", default=None,
        help=("python-can interface and channel, split at the first colon, e.g. "
              f"udp_multicast:{INTERFACE_LOCAL_GROUP}, socketcan:vcan0, virtual, pcan:PCAN_USBBUS1. Default: "
              "python-can's configuration (CAN_INTERFACE, CAN_CHANNEL, ~/can.conf) if it names an interface, else "
              f"udp_multicast on the interface-local group {INTERFACE_LOCAL_GROUP}, which never leaves this host"))
    group.add_argument("-i", "--interface", default=None, metavar="INTERFACE",
                       help="the python-can interface, as can.logger takes it (instead of --bus)")
    group.add_argument("-c", "--channel", default=None, metavar="CHANNEL",
                       help="the channel, as can.logger takes it (with -i, or with a --bus that names none)")
    group.add_argument(
        "--bus-option", dest="bus_options", metavar="KEY=VALUE", action="append", default=[],
        help=("extra can.Bus keyword argument, repeatable, e.g. port=50123, bitrate=500000, hop_limit=1; values "
              "are typed as int, float, true/false or string"))
    group.add_argument("--bus-kwargs", nargs="+", default=[], metavar="KEY=VALUE",
                       help="the same as --bus-option, several at once, as can.logger takes them")
    group.add_argument(
        "--allow-network", action="store_true", default=False,
        help=("allow udp_multicast groups wider than interface-local (e.g. python-can's default ff15:… or IPv4 "
              "groups) and hop_limit > 1: CAN frames then reach the network"))
    group.add_argument("--dbc", type=Path, default=None, metavar="PATH.dbc",
                       help="the message catalogue (default: the one shipped with the package); a team's own "
                            "must define the same messages and signals")


def _spec(ns: argparse.Namespace) -> str | None:
    bus, interface, channel = getattr(ns, "bus", None), getattr(ns, "interface", None), getattr(ns, "channel", None)
    if bus is not None and interface is not None:
        raise BusConfigError("give the bus as --bus INTERFACE[:CHANNEL] or as -i/--interface, not both")
    if interface is not None:
        return interface if channel is None else f"{interface}:{channel}"
    if channel is not None:
        if bus is None:
            raise BusConfigError("-c/--channel needs -i/--interface (or a --bus that names the interface)")
        if ":" in bus:
            raise BusConfigError(f"--bus {bus} names a channel already; -c/--channel {channel} cannot add another")
        return f"{bus}:{channel}"
    return bus


def bus_config_from_args(ns: argparse.Namespace) -> BusConfig:
    """The :class:`BusConfig` of parsed :func:`add_bus_arguments` arguments.

    Runs :func:`check_safety` with ``ns.allow_network`` so a refused bus fails at start-up; pass
    ``allow_network=ns.allow_network`` to :func:`hil.bus.config.open_bus` as well.
    """
    options = [*(getattr(ns, "bus_options", None) or ()), *(getattr(ns, "bus_kwargs", None) or ())]
    cfg = parse_bus_spec(_spec(ns), options)
    check_safety(cfg, bool(getattr(ns, "allow_network", False)))
    return cfg
