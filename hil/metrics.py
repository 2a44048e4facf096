"""Tracking metrics of a run, judged per period of the reference as the paper's notes advise.

The first period is learning (each new region of u_hat meets rules that have not adapted yet);
steady behaviour is judged on the second period.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from .record import RunRecord

# d_hat is compared with d(u) only where the valve is well outside its dead-zone (|u| above this),
# i.e. where the piston moves steadily one way and d(u) is a constant the estimator can learn.
ESTIMATE_MIN_ABS_U_V = 1.5
ESTIMATE_TOLERANCE_V = 0.01


@dataclass(frozen=True)
class Metrics:
    label: str
    period_s: float
    rms_first_m: float
    max_first_m: float
    rms_second_m: float
    max_second_m: float
    u_min_v: float
    u_max_v: float
    d_hat_median_error_v: float  # median |d_hat - d| where |u| > 1.5 V, second period
    d_hat_within_tolerance: float  # fraction of those samples within 0.01 V

    def as_dict(self) -> dict:
        return asdict(self)


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(a * a))) if a.size else math.nan


def _max_abs(a: np.ndarray) -> float:
    return float(np.max(np.abs(a))) if a.size else math.nan


def compute_metrics(record: RunRecord, period_s: float | None, label: str | None = None) -> Metrics:
    t = record["t"]
    if period_s is None:  # a non-periodic reference: judge the two halves of the run
        period_s = (t[-1] - t[0]) / 2 if len(t) > 1 else 1.0
    err = record["x"] - record["x_d"]
    first = t < period_s
    second = (t >= period_s) & (t < 2 * period_s)
    u = record["u"]
    steady = second & (np.abs(u) > ESTIMATE_MIN_ABS_U_V)
    dev = np.abs(record["d_hat"] - record["d"])[steady]
    return Metrics(
        label=record.label if label is None else label,
        period_s=float(period_s),
        rms_first_m=_rms(err[first]),
        max_first_m=_max_abs(err[first]),
        rms_second_m=_rms(err[second]),
        max_second_m=_max_abs(err[second]),
        u_min_v=float(u.min()) if u.size else math.nan,
        u_max_v=float(u.max()) if u.size else math.nan,
        d_hat_median_error_v=float(np.median(dev)) if dev.size else math.nan,
        d_hat_within_tolerance=float(np.mean(dev <= ESTIMATE_TOLERANCE_V)) if dev.size else math.nan,
    )


def _mm(v: float) -> str:
    return "n/a" if math.isnan(v) else f"{v * 1e3:.3f}"


def format_table(metrics: list[Metrics]) -> str:
    """A fixed-width table for the terminal."""
    head = ("run", "RMS 1st [mm]", "max 1st [mm]", "RMS 2nd [mm]", "max 2nd [mm]", "u range [V]",
            "|d_hat-d| med [V]", "within 0.01 V")
    rows = []
    for m in metrics:
        d_med = "n/a" if math.isnan(m.d_hat_median_error_v) else f"{m.d_hat_median_error_v:.5f}"
        within = "n/a" if math.isnan(m.d_hat_within_tolerance) else f"{100 * m.d_hat_within_tolerance:.1f} %"
        rows.append((m.label, _mm(m.rms_first_m), _mm(m.max_first_m), _mm(m.rms_second_m), _mm(m.max_second_m),
                     f"{m.u_min_v:+.2f} .. {m.u_max_v:+.2f}", d_med, within))
    widths = [max(len(str(r[i])) for r in (head, *rows)) for i in range(len(head))]
    def line(r):
        cells = zip(r, widths, strict=True)
        return "  ".join(str(c).ljust(w) if i == 0 else str(c).rjust(w) for i, (c, w) in enumerate(cells))

    lines = [line(r) for r in (head, *rows)]
    lines.insert(1, "  ".join("-" * w for w in widths))
    note = (f"periods of x_d: 1st = learning, 2nd = steady; d_hat compared where |u| > {ESTIMATE_MIN_ABS_U_V} V "
            "in the 2nd period")
    return "\n".join(lines + [note])
