"""The batch simulator: N independent closed loops at once, plant and firmware, as arrays.

Each run is a validated scenario and a law, run as :func:`hil.simulate.run_in_process` runs it
(RK4 at the plant rate, the law at the control rate, the command held between), to within 1e-9 m.
Runs are grouped by what a kernel call must share (step sizes, length, number of rules) and
each group is cut into chunks, so progress can be told and chunks can go to other processes
(:mod:`hil.sweep.cluster`).

Two kernels give the same result: a numba one (:mod:`hil.batch.kernel_numba`, the default when
numba is installed, runs spread over the cores) and a numpy one (:mod:`hil.batch.kernel_numpy`,
vectorised over the runs). Metrics accumulate online (memory O(N)); full traces are kept only for
the runs asked for. A run that diverges (its position leaves +-10 m, or NaN) is flagged and stops
there; the others go on.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..record import RunRecord
from .layout import (
    COL,
    HIST_BINS,
    HIST_HI,
    HIST_LO,
    NCOLS,
    NMETRICS,
    TRACE_COLUMNS,
    Metric,
    group_key,
    row,
)

ENGINES = ("auto", "numba", "numpy")
CHUNK = 256  # runs per kernel call: progress and cluster tasks go by chunks
METRIC_NAMES = ("rms_1st_m", "max_1st_m", "rms_2nd_m", "max_2nd_m", "u_min_v", "u_max_v", "saturated_fraction",
                "dhat_error_median_v", "diverged", "diverged_at_s")


def numba_available() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def resolve_engine(engine: str) -> str:
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}: choose one of {', '.join(ENGINES)}")
    if engine == "auto":
        return "numba" if numba_available() else "numpy"
    if engine == "numba" and not numba_available():
        raise ValueError("the numba engine needs numba: pip install 'ehs-hil[fast]'")
    return engine


@dataclass
class Chunk:
    """One kernel call's worth of runs: picklable, so it can run in another process."""

    plant_dt: float
    control_dt: float
    substeps: int
    n_control: int
    table: np.ndarray
    centres: np.ndarray
    seeds: np.ndarray
    traced: np.ndarray  # (N,) int: the trace slot of each run, -1 for none
    indices: np.ndarray  # the runs' positions in the whole batch


@dataclass
class ChunkResult:
    indices: np.ndarray
    slots: np.ndarray  # the chunk's trace slots (Chunk.traced)
    metrics: np.ndarray  # (N, NMETRICS)
    hist: np.ndarray  # (N, HIST_BINS)
    traces: np.ndarray  # (traced, n_control, len(TRACE_COLUMNS))


def run_chunk(chunk: Chunk, engine: str = "auto") -> ChunkResult:
    engine = resolve_engine(engine)
    n = len(chunk.indices)
    n_traced = int((chunk.traced >= 0).sum())
    metrics = np.zeros((n, NMETRICS))
    hist = np.zeros((n, HIST_BINS), dtype=np.int32)
    traces = np.zeros((n_traced, chunk.n_control, len(TRACE_COLUMNS)))
    if engine == "numba":
        from .kernel_numba import run_group
    else:
        from .kernel_numpy import run_group
    run_group(chunk.table, chunk.centres, chunk.seeds, chunk.plant_dt, chunk.substeps,
              chunk.n_control, chunk.control_dt, chunk.traced, traces, metrics, hist)
    return ChunkResult(chunk.indices, chunk.traced, metrics, hist, traces)


def make_chunks(runs: Sequence[tuple[object, str]], duration_s: float | None = None, trace: Sequence[int] = (),
                chunk_size: int = CHUNK) -> list[Chunk]:
    """Group the runs (scenario, law) and cut the groups into chunks of at most ``chunk_size``."""
    groups: dict[tuple, list[int]] = {}
    rows, centres, seeds = [], [], []
    for i, (scenario, law) in enumerate(runs):
        r, c, s = row(scenario, law)
        rows.append(r)
        centres.append(c)
        seeds.append(s)
        groups.setdefault(group_key(scenario, duration_s), []).append(i)
    traced = set(trace)
    chunks = []
    for (plant_dt, control_dt, substeps, n_control, _), members in groups.items():
        for start in range(0, len(members), chunk_size):
            idx = np.array(members[start:start + chunk_size])
            table = np.array([rows[i] for i in idx]).reshape(len(idx), NCOLS)
            period = table[:, COL["period"]]
            period[np.isnan(period)] = (n_control - 1) * control_dt / 2  # no period: the run's two halves
            slots = np.full(len(idx), -1, dtype=np.int64)
            k = 0
            for j, i in enumerate(idx):
                if i in traced:
                    slots[j] = k
                    k += 1
            chunks.append(Chunk(plant_dt, control_dt, substeps, n_control, table,
                                np.array([centres[i] for i in idx], dtype=np.float64),
                                np.array([seeds[i] for i in idx], dtype=np.uint64), slots, idx))
    return chunks


def median_from_hist(counts: np.ndarray) -> float:
    """The median of |d_hat - d| from its log histogram: the middle of the bin that holds it."""
    total = int(counts.sum())
    if total == 0:
        return math.nan
    b = int(np.searchsorted(np.cumsum(counts), (total + 1) / 2))
    if b == 0:
        return 0.0
    lo, hi = math.log(HIST_LO), math.log(HIST_HI)
    width = (hi - lo) / (HIST_BINS - 1)
    return math.exp(lo + (b - 0.5) * width)


def metrics_of(m: np.ndarray, hist: np.ndarray) -> dict:
    """The metrics of one run from its accumulators (the names of hil.metrics, as the sweep writes them)."""
    diverged = bool(m[Metric.DIVERGED])
    nan = math.nan

    def rms(s, n):
        return math.sqrt(s / n) if n and not diverged else nan

    rows = m[Metric.ROWS]
    return {
        "rms_1st_m": rms(m[Metric.SUM2_1], m[Metric.N_1]),
        "max_1st_m": m[Metric.MAX_1] if m[Metric.N_1] and not diverged else nan,
        "rms_2nd_m": rms(m[Metric.SUM2_2], m[Metric.N_2]),
        "max_2nd_m": m[Metric.MAX_2] if m[Metric.N_2] and not diverged else nan,
        "u_min_v": m[Metric.UMIN] if rows and not diverged else nan,
        "u_max_v": m[Metric.UMAX] if rows and not diverged else nan,
        "saturated_fraction": m[Metric.NSAT] / rows if rows and not diverged else nan,
        "dhat_error_median_v": median_from_hist(hist) if not diverged else nan,
        "diverged": diverged,
        "diverged_at_s": m[Metric.DIVERGED_AT] if diverged else nan,
    }


@dataclass
class BatchResult:
    metrics: list[dict]  # one per run, in the order given
    traces: dict[int, RunRecord] = field(default_factory=dict)  # run index -> full record

    @property
    def diverged(self) -> int:
        return sum(m["diverged"] for m in self.metrics)


def collect(n_runs: int, results: Sequence[ChunkResult], labels: Sequence[str] | None = None) -> BatchResult:
    metrics: list[dict | None] = [None] * n_runs
    traces = {}
    for res in results:
        for j, i in enumerate(res.indices):
            metrics[i] = metrics_of(res.metrics[j], res.hist[j])
            slot = res.slots[j]
            if slot >= 0:
                done = int(res.metrics[j, Metric.ROWS])  # a diverged run's trace ends where it stopped
                cols = {name: res.traces[slot, :done, c].copy() for c, name in enumerate(TRACE_COLUMNS)}
                traces[int(i)] = RunRecord(cols, label=labels[i] if labels is not None else f"run {i}")
    return BatchResult(metrics, traces)  # type: ignore[arg-type]


def simulate_batch(runs: Sequence[tuple[object, str]], duration_s: float | None = None, *, trace: Sequence[int] = (),
                   engine: str = "auto", chunk_size: int = CHUNK, labels: Sequence[str] | None = None,
                   progress: Callable[[int, int], None] | None = None, map_chunks=None) -> BatchResult:
    """Run every (scenario, law) in ``runs``; full traces of the runs whose indices are in ``trace``.

    ``map_chunks(fn, chunks)``, if given, runs the chunks elsewhere (a cluster) and yields their
    results in any order; the default runs them here, one after the other.
    """
    engine = resolve_engine(engine)
    chunks = make_chunks(runs, duration_s, trace, chunk_size)
    total = len(runs)
    done = 0
    results = []
    mapped = map_chunks(run_chunk, chunks, engine) if map_chunks is not None else (
        run_chunk(c, engine) for c in chunks)
    for res in mapped:
        results.append(res)
        done += len(res.indices)
        if progress is not None:
            progress(done, total)
    return collect(total, results, labels)
