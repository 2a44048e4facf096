"""The batch simulator against the scalar path: each run of a batch is the run `hil simulate` makes.

Six parameter sets: each law, both supply profiles, a dead-zone far from the nominal one, sensors
with noise, bias, quantisation and lag. Both kernels, numba and the numpy fallback, over the full
130 s run. Metrics agree with hil.metrics on the scalar record; a diverging run is flagged and
stops, and never stops the batch.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.batch import make_chunks, median_from_hist, simulate_batch
from hil.metrics import compute_metrics
from hil.scenario import Scenario, ScenarioFile, _load_raw, _resolve, load_scenario
from hil.simulate import run_in_process


def variant(base: str, **overrides) -> Scenario:
    """A shipped scenario with dotted-key overrides, validated as a scenario file is."""
    raw = _load_raw(_resolve(base, None))
    for key, value in overrides.items():
        node = raw
        *head, last = key.split("__")
        for part in head:
            node = node.setdefault(part, {})
        node[last] = value
    return Scenario(name=f"{base}+", source="test", spec=ScenarioFile.model_validate(raw))


def _cases():
    noisy = variant("paper-constant", sensors__seed=7,
                    sensors__x={"noise_sd": 2e-5, "resolution": 1e-6},
                    sensors__x_dot={"noise_sd": 1e-4, "lag_s": 2e-3},
                    sensors__x_ddot={"noise_sd": 0.01, "bias": 0.002, "lag_s": 1e-3})
    far = variant("paper-variable", plant__dead_zone_left_v=-1.9, plant__dead_zone_right_v=0.3)
    return [
        ("fuzzy, constant P_s", load_scenario("paper-constant"), "fuzzy"),
        ("fuzzy, sinusoidal P_s", load_scenario("paper-variable"), "fuzzy"),
        ("nocomp, sinusoidal P_s", load_scenario("paper-variable"), "nocomp"),
        ("inverse, far dead-zone", far, "inverse"),
        ("pid, far dead-zone", far, "pid"),
        ("fuzzy, noisy lagging sensors", noisy, "fuzzy"),
    ]


CASES = _cases()


@pytest.fixture(scope="module")
def scalar():
    return [run_in_process(s, law=law) for _, s, law in CASES]


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_each_batch_run_is_its_scalar_run(engine, scalar):
    runs = [(s, law) for _, s, law in CASES]
    res = simulate_batch(runs, trace=range(len(runs)), engine=engine)
    for i, (name, s, _law) in enumerate(CASES):
        tr, ref = res.traces[i], scalar[i]
        assert len(tr) == len(ref) == 52000, name
        assert np.max(np.abs(tr["x"] - ref["x"])) <= 1e-9, name
        assert np.max(np.abs(tr["u"] - ref["u"])) <= 1e-6, name
        m, b = compute_metrics(ref, s.trajectory().period_s), res.metrics[i]
        assert not b["diverged"], name
        for key, batch_key in (("rms_first_m", "rms_1st_m"), ("rms_second_m", "rms_2nd_m"),
                               ("max_second_m", "max_2nd_m"), ("u_min_v", "u_min_v"), ("u_max_v", "u_max_v")):
            assert b[batch_key] == pytest.approx(getattr(m, key), rel=1e-9, abs=1e-15), (name, key)
        # the median from the online histogram: within its bin, 1 %
        if m.d_hat_median_error_v > 1e-7:
            assert b["dhat_error_median_v"] == pytest.approx(m.d_hat_median_error_v, rel=0.01), name
        else:
            assert b["dhat_error_median_v"] <= 1e-7, name
        sat = float(np.mean(np.abs(ref["u"]) >= s.spec.controller.u_limit_v))
        assert b["saturated_fraction"] == pytest.approx(sat, abs=1e-12), name


def test_the_noisy_case_sees_its_sensors():
    # the sensor model changes what the law sees, so the noisy run differs from the ideal one
    ideal = run_in_process(load_scenario("paper-constant"), duration_s=2.0)
    noisy = run_in_process(CASES[-1][1], duration_s=2.0)
    assert np.max(np.abs(noisy["u"] - ideal["u"])) > 1e-7


@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_a_diverging_run_is_flagged_and_the_others_go_on(engine):
    good = load_scenario("paper-constant")
    # kappa this high makes b kappa T > 2: the discrete loop is unstable, and nothing saturates it
    bad = variant("paper-constant", controller__kappa=400.0, controller__u_limit_v=1e9)
    res = simulate_batch([(good, "fuzzy"), (bad, "fuzzy"), (good, "pid")], duration_s=5.0, trace=[1], engine=engine)
    assert [m["diverged"] for m in res.metrics] == [False, True, False]
    assert res.diverged == 1
    assert 0 < res.metrics[1]["diverged_at_s"] < 5.0 and math.isnan(res.metrics[1]["rms_1st_m"])
    assert len(res.traces[1]) == round(res.metrics[1]["diverged_at_s"] / good.control_dt)  # the trace stops there
    ref = compute_metrics(run_in_process(good, duration_s=5.0), good.trajectory().period_s)
    assert res.metrics[0]["rms_1st_m"] == pytest.approx(ref.rms_first_m, rel=1e-9)


def test_runs_are_grouped_by_what_a_kernel_call_shares():
    a, b = load_scenario("paper-constant"), load_scenario("paper-variable")
    faster = variant("paper-constant", run__control_rate_hz=800.0)
    chunks = make_chunks([(a, "fuzzy"), (b, "pid"), (faster, "fuzzy"), (a, "inverse")], chunk_size=2)
    assert sorted(len(c.indices) for c in chunks) == [1, 1, 2]  # a, b, a: 2 + 1; faster alone
    assert sorted(i for c in chunks for i in c.indices) == [0, 1, 2, 3]


def test_median_from_histogram_edges():
    counts = np.zeros(1024, dtype=np.int32)
    assert math.isnan(median_from_hist(counts))
    counts[0] = 5
    assert median_from_hist(counts) == 0.0  # all below 1e-7 V


def test_unknown_engine_is_refused():
    with pytest.raises(ValueError, match="unknown engine"):
        simulate_batch([(load_scenario("paper-constant"), "fuzzy")], duration_s=0.1, engine="cuda")
