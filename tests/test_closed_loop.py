"""Closed loop, in process, 130 s: the paper's results as NOTES.md states them."""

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
    out["baseline"] = compute_metrics(run_in_process(s, compensation=False), s.trajectory().period_s)
    return out


def test_compensated_tracking(runs):
    assert runs["paper-constant"].rms_second_m <= 5e-3


def test_compensation_beats_the_baseline(runs):
    assert runs["baseline"].rms_second_m >= 3 * runs["paper-constant"].rms_second_m
    # The baseline's error is a steady 1.4 to 1.7 cm offset.
    assert 0.012 < runs["baseline"].rms_second_m < 0.018


def test_d_hat_converges_to_d(runs):
    assert runs["paper-constant"].d_hat_median_error_v <= 0.01


def test_variable_supply_pressure_almost_indifferent(runs):
    assert runs["paper-variable"].rms_second_m <= 1.5 * runs["paper-constant"].rms_second_m


def test_deterministic():
    s = load_scenario("paper-variable")
    a = run_in_process(s, 5.0)
    b = run_in_process(s, 5.0)
    for name in a.columns:
        assert np.array_equal(a[name], b[name]), name
    assert len(a) == 2000
