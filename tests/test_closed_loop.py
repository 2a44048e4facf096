"""Closed loop, in process, 130 s: the paper's results as NOTES.md states them.

The run is deterministic, so each bound sits just outside the figure it gives (README, "What a
faithful reproduction shows"): a change to the model, the law or the integration that moves a
figure by more than about 1.5 % fails here and must be made on purpose.
"""

import numpy as np
import pytest

from hil.metrics import compute_metrics
from hil.scenario import load_scenario
from hil.simulate import run_in_process


@pytest.fixture(scope="module")
def runs():
    out = {}
    for name in ("paper-constant", "paper-variable"):
        s = load_scenario(name)
        period = s.trajectory().period_s
        out[name] = compute_metrics(run_in_process(s), period)
    s = load_scenario("paper-constant")
    out["baseline"] = compute_metrics(run_in_process(s, law="nocomp"), s.trajectory().period_s)
    return out


def test_compensated_tracking(runs):
    m = runs["paper-constant"]
    assert 3.45e-3 <= m.rms_second_m <= 3.55e-3  # 3.503 mm
    assert 15.0e-3 <= m.max_second_m <= 15.45e-3  # 15.22 mm: around each velocity reversal
    assert -2.46 <= m.u_min_v <= -2.39 and 2.32 <= m.u_max_v <= 2.39  # -2.426 .. +2.354 V


def test_compensation_beats_the_baseline(runs):
    # The baseline's error is a steady offset of 1.4 to 1.7 cm: 15.22 mm RMS, 4.34 times the compensated.
    assert 15.0e-3 <= runs["baseline"].rms_second_m <= 15.45e-3
    assert runs["baseline"].rms_second_m >= 4.2 * runs["paper-constant"].rms_second_m


def test_d_hat_converges_to_d(runs):
    m = runs["paper-constant"]
    assert m.d_hat_median_error_v <= 0.2e-3  # 0.144 mV where the piston moves one way
    assert m.d_hat_within_tolerance >= 0.90  # 91.4 % of those samples within 0.01 V


def test_variable_supply_pressure_almost_indifferent(runs):
    # 3.705 mm against 3.503 mm: the firmware assumes 7 MPa, d_hat absorbs the error of b
    assert runs["paper-variable"].rms_second_m <= 1.07 * runs["paper-constant"].rms_second_m


def test_deterministic():
    s = load_scenario("paper-variable")
    a = run_in_process(s, 5.0)
    b = run_in_process(s, 5.0)
    for name in a.columns:
        assert np.array_equal(a[name], b[name]), name
    assert len(a) == 2000
