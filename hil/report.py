"""A run record rebuilt from a telemetry recording (``.rrd``), for ``hil report``.

The recording holds the plant's physics at the plant rate and the controller's signals at the
control rate, each node on its own time on the ``sim_time`` timeline. A recording of the two HIL
nodes also says which sample is which (:data:`~hil.telemetry.blueprint.PLANT_SAMPLE_SIGNALS`),
and its rows are joined as ``hil demo`` joins the nodes' step logs (:mod:`hil.join`), so the report
of a run equals its summary and export. A recording of ``hil simulate`` (one process, one clock)
is joined at equal instants of sim time.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import HilError
from .join import join_step_logs
from .record import COLUMN_NAMES, RunRecord
from .telemetry import read_recording
from .telemetry.blueprint import (
    CONTROLLER_D_HAT,
    CONTROLLER_E,
    CONTROLLER_ORIGIN,
    CONTROLLER_SAMPLE_COUNTER,
    CONTROLLER_SAMPLE_FRESH,
    CONTROLLER_SAMPLE_TAKEN,
    CONTROLLER_U,
    CONTROLLER_U_HAT,
    CONTROLLER_X_D,
    PLANT_D_TRUE,
    PLANT_ORIGIN,
    PLANT_P_L,
    PLANT_P_S,
    PLANT_SAMPLE_COUNTER,
    PLANT_SAMPLE_SENT,
    PLANT_U_APPLIED,
    PLANT_X,
    PLANT_X_DDOT,
    PLANT_X_DOT,
)

CONTROLLER_COLUMNS = {"x_d": CONTROLLER_X_D, "u": CONTROLLER_U, "d_hat": CONTROLLER_D_HAT,
                      "u_hat": CONTROLLER_U_HAT, "e": CONTROLLER_E}
PLANT_COLUMNS = {"x": PLANT_X, "d": PLANT_D_TRUE, "x_dot": PLANT_X_DOT, "x_ddot": PLANT_X_DDOT,
                 "p_s": PLANT_P_S, "p_l": PLANT_P_L}
SAMPLE_ENTITIES = (PLANT_SAMPLE_COUNTER, PLANT_SAMPLE_SENT, CONTROLLER_SAMPLE_COUNTER, CONTROLLER_SAMPLE_TAKEN,
                   CONTROLLER_SAMPLE_FRESH)


def record_from_recording(path, trajectory=None) -> RunRecord:
    """The run record of a recording; ``trajectory`` (the scenario's) gives x_d at each sample's
    instant for a recording of the two HIL nodes."""
    rec = read_recording(path)
    missing = [e for e in (*CONTROLLER_COLUMNS.values(), *PLANT_COLUMNS.values()) if e not in rec]
    if missing:
        raise HilError(f"{path}: not a complete HIL recording, missing {', '.join(missing)}")
    label = f"{rec.path.stem}"
    if trajectory is not None and all(e in rec for e in SAMPLE_ENTITIES):
        return _joined(rec, path, trajectory, label)
    return _at_equal_instants(rec, path, label)


def _on(t: np.ndarray, t_src: np.ndarray, v: np.ndarray, fill: float) -> np.ndarray:
    """The values of a series (t_src, v) at the instants t, ``fill`` where it has none."""
    idx = np.minimum(np.searchsorted(t_src, t), max(len(t_src) - 1, 0))
    if not len(t_src):
        return np.full(len(t), fill)
    return np.where(t_src[idx] == t, v[idx], fill)


def _origin(rec, entity: str) -> float:
    if entity not in rec:
        return math.nan
    _, v = rec[entity]
    return float(v[0]) if len(v) else math.nan


def _joined(rec, path, trajectory, label: str) -> RunRecord:
    t_ns, _ = rec[PLANT_X]
    plant = {"t": t_ns / 1e9}
    for name, entity in {**PLANT_COLUMNS, "u": PLANT_U_APPLIED}.items():
        plant[name] = _on(t_ns, *rec[entity], math.nan)
    plant["sample_counter"] = _on(t_ns, *rec[PLANT_SAMPLE_COUNTER], -1.0)
    plant["sample_sent"] = _on(t_ns, *rec[PLANT_SAMPLE_SENT], math.nan)
    c_ns, _ = rec[CONTROLLER_SAMPLE_COUNTER]
    controller = {"t": c_ns / 1e9}
    for name, entity in CONTROLLER_COLUMNS.items():
        controller[name] = _on(c_ns, *rec[entity], math.nan)
    controller["sensor_counter"] = rec[CONTROLLER_SAMPLE_COUNTER][1]
    controller["sample_taken"] = _on(c_ns, *rec[CONTROLLER_SAMPLE_TAKEN], math.nan)
    controller["fresh"] = _on(c_ns, *rec[CONTROLLER_SAMPLE_FRESH], 0.0)
    p0, c0 = _origin(rec, PLANT_ORIGIN), _origin(rec, CONTROLLER_ORIGIN)
    offset = c0 - p0 if math.isfinite(p0) and math.isfinite(c0) else 0.0  # lockstep: both count from sample 0
    record = join_step_logs(plant, controller, offset, trajectory, label)
    if not len(record):
        raise HilError(f"{path}: no controller period could be joined with the plant sample it used")
    return record


def _at_equal_instants(rec, path, label: str) -> RunRecord:
    t_ns, _ = rec[CONTROLLER_U]
    cols: dict[str, np.ndarray] = {}
    for name, entity in CONTROLLER_COLUMNS.items():
        cols[name] = _on(t_ns, *rec[entity], math.nan)
    keep = np.ones(len(t_ns), dtype=bool)
    for name, entity in PLANT_COLUMNS.items():
        t, v = rec[entity]
        idx = np.minimum(np.searchsorted(t, t_ns), len(t) - 1)
        keep &= t[idx] == t_ns
        cols[name] = v[idx]
    if not keep.any():
        raise HilError(f"{path}: the plant's and the controller's samples share no instant of sim_time")
    cols["t"] = t_ns / 1e9
    return RunRecord({k: cols[k][keep] for k in COLUMN_NAMES}, label=label)
