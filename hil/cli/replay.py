"""``hil replay TRACE``: re-run the firmware on a recorded trace and compare its commands, or play
a trace onto a bus (``--to-bus``)."""

from __future__ import annotations

import json
from pathlib import Path

from . import add_parser
from .common import add_law_argument


def add_subparser(subparsers) -> None:
    from ..bus.args import add_bus_arguments

    p = add_parser(
        subparsers, "replay",
        description="Feed the PlantSensors frames of a CAN trace (.blf, .asc, .log) to the firmware, open loop, and "
                    "compare each ValveCommand it produces with the recorded one: the first divergence and the largest "
                    "difference. Exit 0 when they match, 3 when they diverge. With --to-bus, play the trace's plant "
                    "frames onto a bus at their recorded times instead, to drive a controller under test.")
    p.add_argument("trace", type=Path, metavar="TRACE")
    p.add_argument("--scenario", default="paper-constant", metavar="NAME|PATH.toml",
                   help="the scenario the firmware runs (default paper-constant)")
    add_law_argument(p)
    p.add_argument("--timing", choices=("auto", "lockstep", "recorded"), default="auto",
                   help="the samples' reference times: k T as in lockstep, or their times in the trace as in real "
                        "time (default auto: lockstep when every sample was answered once, in order)")
    p.add_argument("--tolerance", type=float, default=0.0, metavar="V",
                   help="a command differing by more than V is a divergence (default 0: exact, after the DBC's "
                        "quantisation)")
    p.add_argument("--json", type=Path, metavar="PATH", help="write the comparison as JSON")
    p.add_argument("--to-bus", action="store_true",
                   help="play the trace onto the bus (the options below) at its recorded times instead")
    p.add_argument("--all-frames", action="store_true",
                   help="--to-bus: play every frame of the trace, not only the plant's")
    add_bus_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..errors import HilError
    from ..replay import PLANT, play_to_bus, replay_trace
    from ..scenario import load_scenario
    from ..verdict import EXIT_OK, EXIT_VERDICT

    if args.to_bus:
        from ..bus.args import bus_config_from_args
        from ..bus.config import open_bus

        cfg = bus_config_from_args(args)
        bus = open_bus(cfg, allow_network=args.allow_network)
        try:
            sent = play_to_bus(args.trace, bus, None if args.all_frames else PLANT, args.dbc)
        finally:
            bus.shutdown()
        print(f"played {sent} frames of {args.trace} onto {cfg.describe()}")
        return EXIT_OK
    if args.tolerance < 0:
        raise HilError(f"--tolerance must be zero or more volts, got {args.tolerance}")
    res = replay_trace(args.trace, load_scenario(args.scenario), args.law, args.timing, args.dbc, args.tolerance)
    print(f"{args.trace}: {res.samples} samples, {res.commands} commands; {res.compared} compared "
          f"({res.timing} timing); largest difference {res.max_difference_v:.6g} V")
    if res.rejected:
        print("frames refused by the codec: " + ", ".join(f"{k} {v}" for k, v in sorted(res.rejected.items())))
    d = res.first_divergence
    if d is not None:
        print(f"first divergence: command {d['index']} at t = {d['t_s']:.4f} s (sample counter {d['sensor_counter']}): "
              f"recorded {d['recorded_v']:+.6f} V, replayed {d['replayed_v']:+.6f} V")
    else:
        print("match: every command equals the recorded one")
    if args.json:
        args.json.write_text(json.dumps(res.as_dict(), indent=2) + "\n")
        print(f"wrote {args.json}")
    return EXIT_OK if res.matches else EXIT_VERDICT
