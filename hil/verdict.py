"""Verdicts for CI: a run's figures as JSON (``--json PATH``) and pass/fail checks on them
(``--fail-if 'rms_2nd_mm > 5'``, repeatable).

The figures are one flat dict of numbers per run, with the unit in each name, so that a check
reads like the tables of the docs: ``rms_2nd_mm``, ``max_2nd_mm``, ``deadline_miss_percent``,
``latency_p99_us`` ... A check names one figure, a comparison and a number. A check on a figure
the command does not have is a usage error, found before the run starts; one that fails makes
the command exit with :data:`EXIT_VERDICT` after printing what failed.

Exit codes of every command: 0 ok, 1 error, 2 usage, 3 a verdict failed, 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import math
import operator
import re
from dataclasses import dataclass
from pathlib import Path

from .errors import HilError

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_VERDICT, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
OPERATORS = {">": operator.gt, ">=": operator.ge, "<": operator.lt, "<=": operator.le, "==": operator.eq,
             "!=": operator.ne}
_CHECK = re.compile(r"^\s*([a-z_][a-z0-9_]*)\s*(>=|<=|==|!=|>|<)\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*$")

#: the figures of a tracking run (hil.metrics), in the units of their names
TRACKING = ("rms_1st_mm", "max_1st_mm", "rms_2nd_mm", "max_2nd_mm", "u_min_v", "u_max_v",
            "d_hat_median_error_v", "d_hat_within_tolerance")
#: the timing figures of a run over the bus (the plant's summary)
TIMING = ("deadline_misses", "deadline_miss_percent", "deadline_misses_late", "latency_p50_us", "latency_p99_us",
          "latency_max_us", "watchdog_trips", "rejected_frames_plant", "rejected_frames_controller",
          "controller_failsafes")


#: the figures of a controller node run alone (its own summary)
CONTROLLER = ("controller_failsafes", "rejected_frames_controller", "stale_periods", "skipped_periods",
              "sample_age_p50_us", "sample_age_p99_us", "plausibility_faults")


class VerdictError(HilError):
    """A ``--fail-if`` that cannot be checked (a usage error: exit 2)."""


@dataclass(frozen=True)
class Check:
    text: str
    name: str
    op: str
    value: float

    def holds(self, figures: dict) -> bool:
        """Whether the failure condition holds; a missing (nan) figure counts as failing."""
        x = figures[self.name]
        return isinstance(x, float) and math.isnan(x) or OPERATORS[self.op](x, self.value)


def parse_check(text: str, known: tuple[str, ...]) -> Check:
    m = _CHECK.match(text)
    if m is None:
        raise VerdictError(f"--fail-if {text!r}: write FIGURE OP NUMBER, e.g. 'rms_2nd_mm > 5' "
                           f"(OP one of {' '.join(OPERATORS)})")
    name, op, value = m.group(1), m.group(2), float(m.group(3))
    if name not in known:
        raise VerdictError(f"--fail-if {text!r}: no figure {name!r} here; this command has: {', '.join(known)}")
    return Check(text, name, op, value)


def add_verdict_arguments(parser: argparse.ArgumentParser, figures: tuple[str, ...]) -> None:
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the run's figures as JSON")
    parser.add_argument("--fail-if", action="append", default=[], metavar="EXPR",
                        help=f"fail the run (exit 3) if EXPR holds, repeatable, e.g. 'rms_2nd_mm > 5'; figures: "
                             f"{', '.join(figures)}")


def parse_checks(args: argparse.Namespace, figures: tuple[str, ...]) -> list[Check]:
    return [parse_check(t, figures) for t in getattr(args, "fail_if", None) or []]


def tracking_figures(metrics) -> dict:
    """hil.metrics.Metrics in the units of the figure names."""
    mm = 1e3
    return {"rms_1st_mm": metrics.rms_first_m * mm, "max_1st_mm": metrics.max_first_m * mm,
            "rms_2nd_mm": metrics.rms_second_m * mm, "max_2nd_mm": metrics.max_second_m * mm,
            "u_min_v": metrics.u_min_v, "u_max_v": metrics.u_max_v,
            "d_hat_median_error_v": metrics.d_hat_median_error_v,
            "d_hat_within_tolerance": metrics.d_hat_within_tolerance}


def timing_figures(plant: dict | None, controller: dict | None) -> dict:
    """The bus run's figures from the nodes' summaries (nan where a node left none)."""
    nan = math.nan
    p, c = plant or {}, controller or {}
    lat = p.get("latency_s") or {}
    by_kind = p.get("deadline_misses_by_kind") or {}
    return {
        "deadline_misses": float(p.get("deadline_misses", nan)),
        "deadline_miss_percent": float(p.get("deadline_miss_percent", nan)),
        "deadline_misses_late": float(by_kind.get("late", nan)),
        "latency_p50_us": lat.get("p50", nan) * 1e6, "latency_p99_us": lat.get("p99", nan) * 1e6,
        "latency_max_us": lat.get("max", nan) * 1e6,
        "watchdog_trips": float(len(p["watchdog_trips"])) if "watchdog_trips" in p else nan,
        "rejected_frames_plant": float((p.get("bus") or {}).get("rejected_total", nan)),
        "rejected_frames_controller": float((c.get("bus") or {}).get("rejected_total", nan)),
        "controller_failsafes": float(c.get("stale_sensor_events", nan)),
    }


def controller_figures(summary: dict) -> dict:
    age = summary.get("sample_age_s") or {}
    nan = math.nan
    return {"controller_failsafes": float(summary.get("stale_sensor_events", nan)),
            "rejected_frames_controller": float((summary.get("bus") or {}).get("rejected_total", nan)),
            "stale_periods": float(summary.get("stale_periods", nan)),
            "skipped_periods": float(summary.get("skipped_periods", nan)),
            "sample_age_p50_us": age.get("p50", nan) * 1e6, "sample_age_p99_us": age.get("p99", nan) * 1e6,
            "plausibility_faults": float(summary.get("plausibility_faults", nan))}


def conclude(args: argparse.Namespace, checks: list[Check], runs: dict[str, dict]) -> int:
    """Write ``--json`` (``runs``: label -> figures) and judge the checks on every run; the exit status."""
    failed = [(label, c, figs[c.name]) for label, figs in runs.items() for c in checks if c.holds(figs)]
    path = getattr(args, "json", None)
    if path is not None:
        doc = {"runs": runs, "checks": [c.text for c in checks],
               "failed": [{"run": label, "check": c.text, "value": v} for label, c, v in failed],
               "verdict": "fail" if failed else "pass"}
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(doc, indent=2, allow_nan=True) + "\n")
        except OSError as exc:
            raise HilError(f"--json {path}: cannot write: {exc.strerror or exc}") from None
        print(f"wrote {path}")
    for label, c, v in failed:
        print(f"verdict: FAIL {label}: {c.text} ({c.name} = {v:.6g})")
    if checks and not failed:
        print(f"verdict: pass ({len(checks)} check{'s' if len(checks) > 1 else ''})")
    return EXIT_VERDICT if failed else EXIT_OK
