"""The run record: one row per control step, the same columns for every way of running.

``hil simulate``, ``hil demo`` and ``hil report`` all produce a :class:`RunRecord`, so metrics,
CSV export and plots are written once.
"""

from __future__ import annotations

import csv
from array import array
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import HilError

# (column, unit, meaning). The first six are the ones every export guarantees.
COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("t", "s", "time of the control step"),
    ("x", "m", "measured piston position"),
    ("x_d", "m", "reference position"),
    ("u", "V", "valve voltage commanded (after saturation)"),
    ("d_hat", "V", "fuzzy estimate of d(u)"),
    ("d", "V", "true d(u) at the applied u (plant side, telemetry only)"),
    ("u_hat", "V", "equivalent control"),
    ("e", "m/s^2", "combined tracking error"),
    ("x_dot", "m/s", "measured piston velocity"),
    ("x_ddot", "m/s^2", "measured piston acceleration"),
    ("p_s", "Pa", "true supply pressure"),
    ("p_l", "Pa", "load pressure"),
)
COLUMN_NAMES = tuple(c[0] for c in COLUMNS)


class RowLog:
    """A node's step log: rows of floats packed in an ``array('d')`` (8 bytes a value), so a
    long run costs a fifth of the memory of a list of tuples; appending stays one call."""

    __slots__ = ("names", "_data")

    def __init__(self, names: tuple[str, ...]) -> None:
        self.names = names
        self._data = array("d")

    def append(self, row: tuple[float, ...]) -> None:
        self._data.extend(row)

    def __len__(self) -> int:
        return len(self._data) // len(self.names)

    def __getitem__(self, i: int) -> tuple[float, ...]:
        n = len(self.names)
        i = i + len(self) if i < 0 else i
        if not 0 <= i < len(self):
            raise IndexError(i)
        return tuple(self._data[i * n:(i + 1) * n])

    def columns(self) -> dict[str, np.ndarray]:
        data = np.frombuffer(self._data, dtype=float).reshape(-1, len(self.names)) if self._data else \
            np.zeros((0, len(self.names)))
        return {name: data[:, i].copy() for i, name in enumerate(self.names)}


def rows_to_columns(rows: Iterable[tuple[float, ...]], names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Rows of floats (one tuple per step) as one array per column."""
    data = np.asarray(list(rows), dtype=float).reshape(-1, len(names))
    return {name: data[:, i].copy() for i, name in enumerate(names)}


def write_columns_csv(path: str | Path, columns: dict[str, np.ndarray]) -> Path:
    """Columns of floats as a CSV file with a header line."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        data = np.column_stack([np.asarray(c, dtype=float) for c in columns.values()]) if columns else np.zeros((0, 0))
        np.savetxt(path, data.reshape(-1, len(columns)), fmt="%.9g", delimiter=",", header=",".join(columns),
                   comments="")
    except OSError as exc:
        raise HilError(f"cannot write {path}: {exc.strerror or exc}") from None
    return path


@dataclass
class RunRecord:
    columns: dict[str, np.ndarray]
    label: str = ""

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __len__(self) -> int:
        return len(self.columns["t"])

    @classmethod
    def from_rows(cls, rows: Iterable[tuple[float, ...]], label: str = "") -> RunRecord:
        return cls(rows_to_columns(rows, COLUMN_NAMES), label)

    def write_csv(self, path: str | Path) -> Path:
        return write_columns_csv(path, {n: self.columns[n] for n in COLUMN_NAMES})

    @classmethod
    def read_csv(cls, path: str | Path) -> RunRecord:
        path = Path(path)
        try:
            with open(path, newline="") as f:
                reader = csv.reader(f)
                header = next(reader)
                missing = [n for n in COLUMN_NAMES if n not in header]
                if missing:
                    raise HilError(f"{path}: missing columns {', '.join(missing)}")
                idx = [header.index(n) for n in COLUMN_NAMES]
                rows = [tuple(float(r[i]) for i in idx) for r in reader]
        except (OSError, StopIteration, ValueError, IndexError) as exc:
            raise HilError(f"{path}: not a run CSV: {exc}") from None
        return cls.from_rows(rows, label=path.stem)
