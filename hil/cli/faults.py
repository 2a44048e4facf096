"""``hil faults``: run the fault matrix and say, case by case, whether the expected reaction happened."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..bus.args import add_bus_arguments, bus_config_from_args
from ..errors import HilError
from ..scenario import load_scenario
from ..verdict import EXIT_VERDICT as VERDICT_FAILED  # an expected reaction did not happen
from . import add_parser


def add_subparser(subparsers) -> None:
    p = add_parser(
        subparsers, "faults",
        description="Run a short hil demo per fault (lockstep where the fault allows, else real time), each fault "
                    "from t = 2 s, and print a table: the fault, the expected reaction, what happened, the reaction "
                    f"time, whether the loop recovered, frames rejected against injected, and the tracking error "
                    f"after it against a run without. Exits {VERDICT_FAILED} when an expected reaction did not "
                    "happen.")
    p.add_argument("--scenario", default="paper-constant", metavar="NAME|PATH.toml",
                   help="the scenario (default paper-constant)")
    add_bus_arguments(p)
    p.add_argument("--json", type=Path, metavar="PATH", help="write every row as JSON too")
    p.add_argument("--only", action="append", metavar="TEXT",
                   help="run only the cases whose name contains TEXT (repeatable)")
    p.add_argument("--list", action="store_true", help="list the cases and their expected reactions, run nothing")
    p.set_defaults(func=run)


def _ms(v) -> str:
    return "" if v is None else f"{v * 1e3:.1f} ms"


def _cell(v) -> str:
    return "" if v is None else ("yes" if v is True else "no" if v is False else str(v))


def format_table(rows: list[dict]) -> str:
    head = ("case", "fault", "ok", "reaction", "recovered", "rejected/injected", "RMS after [mm]", "what happened")
    body = []
    for r in rows:
        rms = "" if r.get("rms_after_mm") is None else (
            f"{r['rms_after_mm']:.3f} ({r['rms_after_without_fault_mm']:.3f} without)")
        rej = "" if r.get("rejected") is None else f"{r['rejected']}/{r.get('injected', '')}"
        body.append((r["case"], " ".join(r["faults"]), "ok" if r["ok"] else "FAILED", _ms(r.get("reaction_s")),
                     _cell(r.get("recovered")), rej, rms, r["happened"]))
    widths = [max(len(str(x[i])) for x in (head, *body)) for i in range(len(head) - 1)]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(x[:-1], widths, strict=True)) + "  " + x[-1]
             for x in (head, *body)]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def run(args) -> int:
    from ..fault_matrix import baselines, cases, run_case  # the demo machinery only when it runs

    scenario = load_scenario(args.scenario)
    chosen = [c for c in cases() if not args.only or any(t in c.name for t in args.only)]
    if not chosen:
        raise HilError(f"--only {' '.join(args.only)}: no case matches; hil faults --list shows them")
    if args.list:
        for c in chosen:
            print(f"{c.name}: {' '.join(c.faults)} ({'lockstep' if c.lockstep else 'real time'})\n    {c.expected}")
        return 0
    bus = bus_config_from_args(args)
    print(f"hil faults: {len(chosen)} cases, {scenario.name}, faults from t = 2 s", file=sys.stderr)
    base = baselines(scenario, args.scenario, bus, dbc=args.dbc)
    rows = []
    for i, case in enumerate(chosen, 1):
        row = run_case(case, scenario, args.scenario, bus, base, args.dbc)
        rows.append(row)
        print(f"[{i}/{len(chosen)}] {case.name}: {'ok' if row['ok'] else 'FAILED'}: {row['happened']}",
              file=sys.stderr)
    print(format_table(rows))
    failed = [r["case"] for r in rows if not r["ok"]]
    print(f"{len(rows) - len(failed)} of {len(rows)} expected reactions met"
          + (f"; not met: {', '.join(failed)}" if failed else ""))
    if args.json:
        try:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps({"cases": rows, "failed": failed}, indent=1))
        except OSError as exc:
            raise HilError(f"cannot write {args.json}: {exc.strerror or exc}") from None
        print(f"wrote {args.json}")
    return VERDICT_FAILED if failed else 0
