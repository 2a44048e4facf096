"""The paper's four panels as PNG files: tracking, control voltage, tracking error, d_hat vs d(u).

Several records (e.g. a run and its uncompensated baseline) are drawn on the same axes so the
benefit of the compensation is seen side by side.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display needed
import matplotlib.pyplot as plt  # noqa: E402

from .errors import HilError  # noqa: E402
from .record import RunRecord  # noqa: E402

PANEL_FILES = {  # title -> file suffix
    "Tracking performance": "tracking",
    "Control voltage": "control",
    "Tracking error": "error",
    "Convergence of d_hat(u_hat) to d(u)": "deadzone",
}


def _slug(label: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in label).strip("-").replace("--", "-")


def write_plots(records: list[RunRecord], out_dir: str | Path, name: str | None = None) -> list[Path]:
    """Write ``<name>-<panel>.png`` for the four panels; returns the paths written."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise HilError(f"cannot create plot directory {out}: {exc.strerror or exc}") from None
    name = name or _slug(records[0].label)
    paths = []

    def panel(title, ylabel, draw):
        """One figure: ``draw(ax)`` adds the lines; labels, legend, grid and the file are shared."""
        fig, ax = plt.subplots(figsize=(7, 4))
        draw(ax)
        ax.set(xlabel="t [s]", ylabel=ylabel, title=title)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        path = out / f"{name}-{PANEL_FILES[title]}.png"
        try:
            fig.savefig(path, dpi=110)
        except OSError as exc:
            raise HilError(f"cannot write {path}: {exc.strerror or exc}") from None
        finally:
            plt.close(fig)
        paths.append(path)

    def tracking(ax):
        ax.plot(records[0]["t"], records[0]["x_d"], "k--", lw=1.2, label="x_d")
        for r in records:
            ax.plot(r["t"], r["x"], lw=1, label=f"x: {r.label}")

    def control(ax):
        for r in records:
            ax.plot(r["t"], r["u"], lw=0.8, label=r.label)

    def error(ax):
        for r in records:
            ax.plot(r["t"], (r["x"] - r["x_d"]) * 1e3, lw=0.8, label=r.label)

    def deadzone(ax):
        r = records[0]
        ax.plot(r["t"], r["d"], "k", lw=1.2, label="d(u) (true)")
        ax.plot(r["t"], r["d_hat"], lw=0.9, label=f"d_hat: {r.label}")

    panel("Tracking performance", "position [m]", tracking)
    panel("Control voltage", "u [V]", control)
    panel("Tracking error", "x - x_d [mm]", error)
    panel("Convergence of d_hat(u_hat) to d(u)", "[V]", deadzone)
    return paths
