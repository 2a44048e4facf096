"""One run record from the two nodes' step logs: joined by the sample each command was computed
from, never by row index.

A node skips the periods of a host stall and writes no row for them, so row k of the controller is
not plant step k times the rate ratio. Each controller row names the sample it used (its 4-bit
alive counter, and when the controller took it in, on its clock); each plant row names the sample
it sent (counter, and the clock time just before it was sent). On one host both clocks are the
same CLOCK_MONOTONIC, so a sample was sent before it was taken in, and a controller row pairs with
the newest plant sample of that counter sent before. A used sample is at most the sample-age
bound old, far less than the 16 sensor cycles after which the counter repeats. Periods run with
a held sample have no sample of their own and are left out.

The controller's reference time starts when it entered Running: ``offset_s`` is that instant in
the plant's sim time (0 in lockstep, where both count from the first sample). The tracking error
is the plant's state at the sample's instant against x_d at the same instant.
"""

from __future__ import annotations

import math

import numpy as np

from .record import COLUMN_NAMES, RunRecord

COUNTER_WRAP = 16  # the E2E alive counter is 4 bits


def reference_offset(plant_summary: dict, controller_summary: dict) -> float:
    """Reference time 0 of the controller in the plant's sim time."""
    if plant_summary.get("mode") == "lockstep":
        return 0.0
    p, c = plant_summary.get("origin_s"), controller_summary.get("origin_s")
    return c - p if p is not None and c is not None else 0.0


def match_samples(plant: dict[str, np.ndarray], controller: dict[str, np.ndarray]) -> np.ndarray:
    """For each controller row the plant row of the sample it used, or -1."""
    sent_rows = np.flatnonzero(plant["sample_counter"] >= 0)
    sent = plant["sample_sent"][sent_rows]
    counters = plant["sample_counter"][sent_rows].astype(int)
    taken = controller["sample_taken"]
    wanted = controller["sensor_counter"].astype(int)
    usable = np.isfinite(taken) & (controller["fresh"] > 0)
    latest = np.searchsorted(sent, np.where(usable, taken, -np.inf), side="right") - 1
    match = np.full(len(taken), -1)
    for back in range(COUNTER_WRAP):
        j = latest - back
        open_ = (match < 0) & usable & (j >= 0)
        jj = np.where(open_, j, 0)
        hit = open_ & (counters[jj] == wanted) if len(counters) else open_ & False
        match[hit] = sent_rows[jj[hit]]
    return match


def reference_at(trajectory, t: np.ndarray) -> np.ndarray:
    return np.array([trajectory.sample(float(ti))[0] for ti in t])


def join_step_logs(plant: dict[str, np.ndarray], controller: dict[str, np.ndarray], offset_s: float, trajectory,
                 label: str) -> RunRecord:
    """The run record (the columns of ``hil simulate``): x, x', x'', P_s, P_L and the true d(u)
    from the plant step of each row's sample, u, u_hat, d_hat and e from the controller, t and
    x_d at the sample's instant in reference time."""
    match = match_samples(plant, controller)
    k = np.flatnonzero(match >= 0)
    j = match[k]
    t = plant["t"][j] - offset_s
    cols = {
        "t": t, "x": plant["x"][j], "x_d": reference_at(trajectory, t), "u": controller["u"][k],
        "d_hat": controller["d_hat"][k], "d": plant["d"][j], "u_hat": controller["u_hat"][k],
        "e": controller["e"][k], "x_dot": plant["x_dot"][j], "x_ddot": plant["x_ddot"][j],
        "p_s": plant["p_s"][j], "p_l": plant["p_l"][j],
    }
    assert tuple(cols) == COLUMN_NAMES
    return RunRecord(cols, label=label)


def plant_tracking_rms(plant: dict[str, np.ndarray], offset_s: float, trajectory, t0: float = -math.inf,
                       t1: float = math.inf) -> float:
    """RMS of x - x_d at every plant step whose reference time lies in [t0, t1): the physics'
    own tracking, without the controller's record."""
    t = plant["t"] - offset_s
    m = (t >= max(t0, 0.0)) & (t < t1)
    if not m.any():
        return math.nan
    e = plant["x"][m] - reference_at(trajectory, t[m])
    return float(np.sqrt(np.mean(e * e)))
