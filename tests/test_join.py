"""The join of the two nodes' step logs (hil.join), on step logs made here with a gap in them.

The controller skips 40 periods (a host stall) and holds a sample once; after the gap every row
must still pair with the plant step of the very sample it used, and the tracking error must be
the plant's state against x_d at that instant: the row-index join this replaced lagged x by the
length of the gap from there on.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim.reference import SineTrajectory
from hil.join import join_step_logs, match_samples, plant_tracking_rms

H, T = 1.25e-3, 2.5e-3
TRAJ = SineTrajectory()
ORIGIN = 1000.0  # the plant's clock at its sim time 0
OFFSET = 0.3e-3  # the controller's reference time 0 in the plant's sim time


def _plant(n: int) -> dict[str, np.ndarray]:
    t = np.arange(n) * H
    x = 0.5 * np.sin(0.1 * t) + 1e-3 * np.sin(3 * t)  # x_d plus a known error
    return {"t": t, "x": x, "x_dot": np.cos(t), "x_ddot": np.sin(t), "u": np.sin(7 * t), "d": np.full(n, 0.9),
            "p_s": np.full(n, 7e6), "p_l": np.zeros(n), "sample_counter": (np.arange(n) % 16).astype(float),
            "sample_sent": ORIGIN + t + 20e-6}


def _controller(plant: dict, skip: range, held: int) -> tuple[dict, list[int]]:
    """A row per period, from plant step 2k's sample, taken in 150 us after it was sent; none in
    ``skip``; row ``held`` reuses the previous sample."""
    rows, used = [], []
    for k in range(len(plant["t"]) // 2):
        if k in skip:
            continue
        j = 2 * k if k != held else 2 * (k - 1)
        rows.append((plant["t"][2 * k] - OFFSET, j % 16, plant["sample_sent"][j] + 150e-6, 0.0 if k == held else 1.0,
                     0.01 * k))
        used.append(j)
    t, counter, taken, fresh, u = map(np.asarray, zip(*rows, strict=True))
    nan = np.full(len(t), np.nan)
    return {"t": t, "sensor_counter": counter, "sample_taken": taken, "fresh": fresh, "u": u, "u_hat": nan,
            "d_hat": nan, "e": nan}, used


def test_rows_after_a_gap_pair_with_the_sample_they_used():
    plant = _plant(4000)  # 5 s, the 4-bit counter wrapping every 20 ms
    controller, used = _controller(plant, skip=range(800, 840), held=1200)
    match = match_samples(plant, controller)
    fresh = controller["fresh"] > 0
    assert np.array_equal(match[fresh], np.asarray(used)[fresh])
    assert (match[~fresh] == -1).all()  # a held sample has no instant of its own
    rec = join_step_logs(plant, controller, OFFSET, TRAJ, "test")
    assert len(rec) == len(used) - 1
    np.testing.assert_array_equal(rec["t"], plant["t"][match[fresh]] - OFFSET)
    np.testing.assert_array_equal(rec["x"], plant["x"][match[fresh]])
    np.testing.assert_allclose(rec["x_d"], [TRAJ.sample(t)[0] for t in rec["t"]], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(rec["u"], controller["u"][fresh])  # the controller's own columns
    err = rec["x"] - rec["x_d"]  # the error made in _plant, shifted by the offset only
    shifted = plant["x"][match[fresh]] - 0.5 * np.sin(0.1 * (plant["t"][match[fresh]] - OFFSET))
    np.testing.assert_allclose(err, shifted, rtol=0, atol=1e-15)


def test_the_joined_rms_is_the_plants_own_against_x_d():
    plant = _plant(8000)
    controller, _ = _controller(plant, skip=range(1500, 1540), held=-1)
    rec = join_step_logs(plant, controller, OFFSET, TRAJ, "test")
    e = rec["x"] - rec["x_d"]
    joined = math.sqrt(float(np.mean(e * e)))
    own = plant_tracking_rms(plant, OFFSET, TRAJ, rec["t"][0], rec["t"][-1] + T)
    assert joined == pytest.approx(own, rel=0.01)  # the gap holds 1 % of the run, sampled at half the rate


def test_a_sample_taken_in_late_still_pairs_with_itself():
    """A held-up controller took the sample in 1.1 ms late, after the plant sent the next one."""
    plant = _plant(400)
    controller, used = _controller(plant, skip=range(0), held=-1)
    controller["sample_taken"][50] += 1.1e-3
    assert match_samples(plant, controller)[50] == used[50]
