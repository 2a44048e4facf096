"""A sweep's figures: the RMS heatmap of a two-key grid (a panel per law), the ECDF of RMS per
law, and the tracking of each law's worst run, re-run with full traces."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display needed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402

from .run import SweepOutcome, rerun_traced, worst_runs  # noqa: E402


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def heatmap(outcome: SweepOutcome, out: Path) -> Path | None:
    """Two grid keys and no random draws: RMS (mm) over the grid, one panel per law."""
    spec = outcome.spec
    if len(spec.grid) != 2 or spec.random:
        return None
    kx, ky = list(spec.grid)
    xs, ys = spec.grid[kx], spec.grid[ky]
    laws = list(outcome.summary)
    fig, axes = plt.subplots(1, len(laws), figsize=(4.2 * len(laws), 3.8), squeeze=False)
    rms = {law: np.full((len(ys), len(xs)), np.nan) for law in laws}
    for row in outcome.rows():
        v = np.inf if row["diverged"] else row["rms_2nd_m"] * 1e3
        rms[row["law"]][ys.index(row[ky]), xs.index(row[kx])] = v
    finite = np.concatenate([a[np.isfinite(a) & (a > 0)] for a in rms.values()])
    vmax = float(finite.max()) if finite.size else 1.0
    # one log scale for every panel: the laws differ by orders of magnitude
    norm = LogNorm(vmin=max(float(finite.min()), vmax * 1e-6) if finite.size else 1e-3, vmax=vmax)
    def edges(v):  # cell edges halfway between the values, so that each cell is centred on its value
        v = np.sort(np.asarray(v, dtype=float))
        mid = (v[1:] + v[:-1]) / 2 if v.size > 1 else np.array([])
        lo = v[0] - (mid[0] - v[0] if mid.size else 0.5)
        hi = v[-1] + (v[-1] - mid[-1] if mid.size else 0.5)
        return np.concatenate([[lo], mid, [hi]])

    order_x, order_y = np.argsort(xs), np.argsort(ys)
    for ax, law in zip(axes[0], laws, strict=True):
        grid = np.where(np.isinf(rms[law]), vmax, rms[law])[np.ix_(order_y, order_x)]
        im = ax.pcolormesh(edges(xs), edges(ys), grid, norm=norm, cmap="viridis")
        ax.set_title(f"{law}: RMS 2nd period [mm]" + ("" if np.isfinite(rms[law]).all() else " (diverged: top colour)"))
        ax.set_xlabel(kx)
        ax.set_ylabel(ky)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.85)
    fig.savefig(out / "rms-heatmap.png", dpi=110)
    plt.close(fig)
    return out / "rms-heatmap.png"


def ecdf(outcome: SweepOutcome, out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for law, s in outcome.summary.items():
        rms = np.sort([m["rms_2nd_m"] * 1e3 for lw, m in zip(outcome.laws, outcome.result.metrics, strict=True)
                       if lw == law and not m["diverged"]])
        if rms.size:
            ax.step(rms, np.arange(1, rms.size + 1) / s["runs"], where="post",
                    label=f"{law} ({s['diverged']} diverged)")
    spec_mm = next(iter(outcome.summary.values()))["spec_rms_m"] * 1e3
    ax.axvline(spec_mm, color="k", ls=":", lw=1, label=f"spec {spec_mm:g} mm")
    ax.set_xscale("log")
    ax.set_xlabel("RMS tracking error, 2nd period [mm]")
    ax.set_ylabel("fraction of runs")
    ax.set_ylim(0, 1.02)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    return _save(fig, out / "rms-ecdf.png")


def worst_tracking(outcome: SweepOutcome, out: Path, engine: str = "auto") -> Path:
    worst = worst_runs(outcome)
    rows = list(worst.values())
    traced = rerun_traced(outcome, rows, engine)
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.6), sharex=True)
    for k, (law, j) in enumerate(worst.items()):
        rec = traced.traces[k]
        line, = axes[0].plot(rec["t"], rec["x"], lw=1, label=f"{law}: run {outcome.points[j]}")
        axes[1].plot(rec["t"], (rec["x"] - rec["x_d"]) * 1e3, lw=1, color=line.get_color())
    rec = traced.traces[0]
    axes[0].plot(rec["t"], rec["x_d"], "k--", lw=0.8, label="x_d")
    axes[0].set_ylabel("x [m]")
    axes[0].legend(fontsize=8)
    axes[0].set_title("the worst run of each law")
    axes[1].set_ylabel("x - x_d [mm]")
    axes[1].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    return _save(fig, out / "worst-tracking.png")


def write_plots(outcome: SweepOutcome, out: Path, engine: str = "auto") -> list[Path]:
    paths = [p for p in (heatmap(outcome, out), ecdf(outcome, out), worst_tracking(outcome, out, engine)) if p]
    return paths
