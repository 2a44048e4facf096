"""Running a sweep: every drawn run with every law, in one batch, then the outputs.

Writes ``runs.csv`` (one row per run and law), ``summary.json`` (the per-law summary the command
prints) and the plots (:mod:`hil.sweep.plots`).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..batch import METRIC_NAMES, BatchResult, simulate_batch
from ..errors import HilError
from .spec import SweepSpec, draw_values, run_scenarios


@dataclass
class SweepOutcome:
    spec: SweepSpec
    values: list[dict]  # the swept values of each run
    scenarios: list  # each run's scenario
    laws: list[str]  # per row
    points: list[int]  # per row: the run (index into values)
    result: BatchResult
    summary: dict

    def rows(self):
        for j, (law, i) in enumerate(zip(self.laws, self.points, strict=True)):
            yield {"run": i, "law": law, **self.values[i], **self.result.metrics[j]}


def summarise(laws: list[str], metrics: list[dict], spec_rms_m: float) -> dict:
    """Per law: runs, diverged, median, p95 and worst RMS (2nd period), fraction within the spec."""
    out = {}
    for law in dict.fromkeys(laws):
        ms = [m for lw, m in zip(laws, metrics, strict=True) if lw == law]
        rms = np.array([m["rms_2nd_m"] for m in ms if not m["diverged"]])
        diverged = sum(m["diverged"] for m in ms)
        out[law] = {
            "runs": len(ms),
            "diverged": diverged,
            "rms_2nd_median_m": float(np.median(rms)) if rms.size else math.nan,
            "rms_2nd_p95_m": float(np.percentile(rms, 95)) if rms.size else math.nan,
            "rms_2nd_worst_m": math.inf if diverged else (float(rms.max()) if rms.size else math.nan),
            "within_spec_fraction": float(np.sum(rms <= spec_rms_m)) / len(ms) if ms else math.nan,
            "spec_rms_m": spec_rms_m,
        }
    return out


def format_summary(summary: dict) -> str:
    head = ("law", "runs", "diverged", "RMS median [mm]", "RMS p95 [mm]", "RMS worst [mm]", "within spec")
    rows = []
    for law, s in summary.items():
        rows.append((law, str(s["runs"]), str(s["diverged"]), f"{s['rms_2nd_median_m'] * 1e3:.3f}",
                     f"{s['rms_2nd_p95_m'] * 1e3:.3f}", f"{s['rms_2nd_worst_m'] * 1e3:.3f}",
                     f"{100 * s['within_spec_fraction']:.1f} %"))
    widths = [max(len(r[i]) for r in (head, *rows)) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True)))
             for r in (head, *rows)]
    lines.insert(1, "  ".join("-" * w for w in widths))
    spec = next(iter(summary.values()))["spec_rms_m"] * 1e3
    lines.append(f"RMS of the tracking error over the 2nd period of x_d; spec: RMS <= {spec:g} mm")
    return "\n".join(lines)


def run_sweep(spec: SweepSpec, *, engine: str = "auto", spec_rms_m: float = 5e-3, map_chunks=None,
              progress=None, chunk_size: int = 256) -> SweepOutcome:
    values = draw_values(spec)
    scenarios = run_scenarios(spec, values)
    runs, laws, points = [], [], []
    for law in spec.laws:  # law-major: a law's runs share kernel chunks
        for i, s in enumerate(scenarios):
            runs.append((s, law))
            laws.append(law)
            points.append(i)
    result = simulate_batch(runs, spec.duration_s, engine=engine, map_chunks=map_chunks, progress=progress,
                            chunk_size=chunk_size)
    return SweepOutcome(spec, values, scenarios, laws, points, result, summarise(laws, result.metrics, spec_rms_m))


def write_outputs(outcome: SweepOutcome, out: Path) -> list[Path]:
    try:
        out.mkdir(parents=True, exist_ok=True)
        path = out / "runs.csv"
        columns = ["run", "law", *outcome.spec.keys, *METRIC_NAMES]
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=columns)
            w.writeheader()
            for row in outcome.rows():
                w.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in row.items()})
        summary = out / "summary.json"
        summary.write_text(json.dumps({"spec": str(outcome.spec.path), "base": outcome.spec.base_name,
                                       "laws": outcome.summary, "runs": len(outcome.values)}, indent=2) + "\n")
    except OSError as exc:
        raise HilError(f"{out}: cannot write the sweep's outputs: {exc.strerror or exc}") from None
    return [path, summary]


def worst_runs(outcome: SweepOutcome) -> dict[str, int]:
    """Per law, the row of its worst run: the first to diverge, else the largest RMS."""
    worst = {}
    for law in outcome.summary:
        rows = [j for j, lw in enumerate(outcome.laws) if lw == law]
        ms = outcome.result.metrics
        diverged = [j for j in rows if ms[j]["diverged"]]
        worst[law] = diverged[0] if diverged else max(rows, key=lambda j: ms[j]["rms_2nd_m"])
    return worst


def rerun_traced(outcome: SweepOutcome, rows: list[int], engine: str = "auto") -> BatchResult:
    """The given rows again, with full traces."""
    runs = [(outcome.scenarios[outcome.points[j]], outcome.laws[j]) for j in rows]
    labels = [f"{outcome.laws[j]}, run {outcome.points[j]}" for j in rows]
    return simulate_batch(runs, outcome.spec.duration_s, trace=range(len(runs)), engine=engine, labels=labels)
