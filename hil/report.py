"""A run record rebuilt from a telemetry recording (``.rrd``), for ``hil report``.

The recording holds the plant's physics at the plant rate and the controller's signals at the
control rate, each on the ``sim_time`` timeline. The record has one row per control step: the
controller's samples, joined with the plant's samples taken at the same simulated instant.
"""

from __future__ import annotations

import numpy as np

from .errors import HilError
from .record import RunRecord
from .telemetry import read_recording
from .telemetry.blueprint import (
    CONTROLLER_D_HAT,
    CONTROLLER_E,
    CONTROLLER_U,
    CONTROLLER_U_HAT,
    CONTROLLER_X_D,
    PLANT_D_TRUE,
    PLANT_P_L,
    PLANT_P_S,
    PLANT_X,
    PLANT_X_DDOT,
    PLANT_X_DOT,
)

CONTROLLER_COLUMNS = {"x_d": CONTROLLER_X_D, "u": CONTROLLER_U, "d_hat": CONTROLLER_D_HAT,
                      "u_hat": CONTROLLER_U_HAT, "e": CONTROLLER_E}
PLANT_COLUMNS = {"x": PLANT_X, "d": PLANT_D_TRUE, "x_dot": PLANT_X_DOT, "x_ddot": PLANT_X_DDOT,
                 "p_s": PLANT_P_S, "p_l": PLANT_P_L}


def record_from_recording(path) -> RunRecord:
    rec = read_recording(path)
    missing = [e for e in (*CONTROLLER_COLUMNS.values(), *PLANT_COLUMNS.values()) if e not in rec]
    if missing:
        raise HilError(f"{path}: not a complete HIL recording, missing {', '.join(missing)}")
    t_ns, _ = rec[CONTROLLER_U]
    cols: dict[str, np.ndarray] = {}
    for name, entity in CONTROLLER_COLUMNS.items():
        t, v = rec[entity]
        if not np.array_equal(t, t_ns):
            t, v = _at(t, v, t_ns, entity)
        cols[name] = v
    keep = np.ones(len(t_ns), dtype=bool)
    plant = {}
    for name, entity in PLANT_COLUMNS.items():
        t, v = rec[entity]
        idx = np.searchsorted(t, t_ns)
        ok = (idx < len(t)) & (t[np.minimum(idx, len(t) - 1)] == t_ns)
        keep &= ok
        plant[name] = v[np.minimum(idx, len(t) - 1)]
    if not keep.any():
        raise HilError(f"{path}: the plant's and the controller's samples share no instant of sim_time")
    out = {"t": t_ns[keep] / 1e9}
    for name in ("x", "x_d", "u", "d_hat", "d", "u_hat", "e", "x_dot", "x_ddot", "p_s", "p_l"):
        out[name] = (cols[name] if name in cols else plant[name])[keep]
    return RunRecord({k: out[k] for k in ("t", "x", "x_d", "u", "d_hat", "d", "u_hat", "e", "x_dot", "x_ddot",
                                          "p_s", "p_l")}, label=f"{rec.path.stem}")


def _at(t: np.ndarray, v: np.ndarray, t_ns: np.ndarray, entity: str) -> tuple[np.ndarray, np.ndarray]:
    idx = np.searchsorted(t, t_ns)
    idx = np.minimum(idx, len(t) - 1)
    return t_ns, np.where(t[idx] == t_ns, v[idx], np.nan)
