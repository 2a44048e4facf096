"""The controller firmware in isolation: fuzzy memberships, adaptation, control law, purity."""

import dataclasses
import math

import pytest

from firmware_sim.control_law import (
    ControllerParams,
    ControllerState,
    Reference,
    Sensors,
    initial_state,
    step,
    step_nocomp,
)
from firmware_sim.fuzzy import PAPER_CENTRES_V, active_rules, estimate
from firmware_sim.model import NominalModel
from firmware_sim.reference import ConstantTrajectory, SineTrajectory
from hil.plant.params import PlantParams

C = PAPER_CENTRES_V


def memberships(centres, u_hat):
    """All N normalised firing strengths psi_r(u_hat), from the two that fire."""
    psi = [0.0] * len(centres)
    i, w_lo, w_hi = active_rules(centres, u_hat)
    psi[i] += w_lo
    psi[i + 1] += w_hi
    return psi


def params(**kw):
    phys = {k: v for k, v in dataclasses.asdict(PlantParams()).items() if not k.startswith("dead_zone")}
    return ControllerParams(model=NominalModel.from_physical(**phys), **kw)


@pytest.mark.parametrize("u", [-3.0, -0.5, -0.3, -0.1, -0.07, -0.05, -0.01, 0.0, 0.02, 0.05, 0.08, 0.1, 0.2, 0.5, 4.0])
def test_memberships_sum_to_one(u):
    psi = memberships(C, u)
    assert len(psi) == 7
    assert sum(psi) == pytest.approx(1.0)
    assert all(0.0 <= w <= 1.0 for w in psi)
    assert sum(w > 0 for w in psi) <= 2


def test_memberships_are_one_at_their_centres():
    for r, c in enumerate(C):
        psi = memberships(C, c)
        assert psi[r] == pytest.approx(1.0)


def test_triangles_are_linear_between_neighbouring_centres():
    # Halfway between -0.1 and -0.05: rules 1 and 2 at one half each.
    psi = memberships(C, -0.075)
    assert psi[1] == pytest.approx(0.5) and psi[2] == pytest.approx(0.5)
    psi = memberships(C, 0.2)  # a quarter of the way from 0.1 to 0.5
    assert psi[5] == pytest.approx(0.75) and psi[6] == pytest.approx(0.25)


def test_shoulders_stay_at_one_beyond_the_ends():
    assert memberships(C, -7.0)[0] == 1.0
    assert memberships(C, 7.0)[6] == 1.0
    assert active_rules(C, -7.0) == (0, 1.0, 0.0)
    assert active_rules(C, 7.0) == (5, 0.0, 1.0)


def test_estimate_is_weighted_average():
    weights = [1, 2, 3, 4, 5, 6, 7]
    assert estimate(weights, C, -0.075) == pytest.approx(2.5)
    assert estimate(weights, C, 9.0) == 7


def steady_inputs(e_sign):
    # A sensor sample that puts the combined error e at a chosen sign, piston moving right.
    ref = Reference(0.0, 0.05, 0.0, 0.0)
    y = Sensors(0.001 * e_sign, 0.05, 0.0)
    return y, ref


def test_adaptation_moves_against_the_error():
    p = params()
    y, ref = steady_inputs(+1)  # x above x_d: e > 0
    u, s1, diag = step(p, initial_state(p), y, ref)
    assert diag.e > 0
    i, w_lo, w_hi = active_rules(C, diag.u_hat)
    assert s1.d_hat_rules[i] < 0 or s1.d_hat_rules[i + 1] < 0
    # Exactly the Euler step of D' = -phi e Psi.
    assert s1.d_hat_rules[i + 1] == pytest.approx(-p.phi * diag.e * w_hi * p.sample_period_s)
    y, ref = steady_inputs(-1)
    _, s2, diag = step(p, initial_state(p), y, ref)
    assert diag.e < 0 and max(s2.d_hat_rules) > 0


def test_only_firing_rules_adapt():
    p = params()
    y, ref = steady_inputs(+1)
    _, s1, diag = step(p, initial_state(p), y, ref)
    i, _, _ = active_rules(C, diag.u_hat)
    untouched = [d for r, d in enumerate(s1.d_hat_rules) if r not in (i, i + 1)]
    assert untouched == [0.0] * 5


def test_control_law_as_written():
    p = params()
    rules = ControllerState((0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7))
    y = Sensors(0.01, 0.04, 0.001)
    ref = Reference(0.0, 0.05, -0.001, -0.0005)
    u, _, d = step(p, rules, y, ref)
    m = p.model
    ex, ev, ea = 0.01, -0.01, 0.002
    e = ea + 16 * ev + 64 * ex
    num = m.a0 * 0.01 + m.a1 * 0.04 + m.a2 * 0.001 - 0.0005 - 16 * ea - 64 * ev
    b = m.input_gain(m.load_pressure(0.01, 0.04, 0.001), math.copysign(1, num))
    assert d.e == pytest.approx(e)
    assert d.u_hat == pytest.approx(num / b)
    # -kappa*e sits outside b^-1, as in eq. (lei).
    assert u == pytest.approx(d.u_hat + estimate(rules.d_hat_rules, C, d.u_hat) - p.kappa * e)


def test_saturation():
    p = params()
    y = Sensors(-0.3, 0.0, 0.0)  # far below the reference: a huge positive command
    ref = Reference(0.2, 0.0, 0.0, 0.0)
    u, _, diag = step(p, initial_state(p), y, ref)
    assert u == 10.0 and diag.saturated
    u, _, diag = step(p, initial_state(p), Sensors(0.3, 0.0, 0.0), Reference(-0.2, 0.0, 0.0, 0.0))
    assert u == -10.0 and diag.saturated
    u, _, diag = step(params(u_limit_v=3.0), initial_state(p), y, ref)
    assert u == 3.0


def test_no_compensation_baseline():
    p = params(law="nocomp")
    s0 = ControllerState((0.5,) * 7)
    y, ref = steady_inputs(+1)
    u, s1, diag = step_nocomp(p, s0, y, ref)
    assert diag.d_hat == 0.0 and s1 == s0
    assert u == pytest.approx(diag.u_hat - diag.e)


def test_step_is_pure_and_deterministic():
    p = params()
    s0 = initial_state(p)
    y, ref = steady_inputs(+1)
    a = step(p, s0, y, ref)
    b = step(p, s0, y, ref)
    assert a == b
    assert s0 == initial_state(p)  # the input state is not mutated
    assert len(a[1].d_hat_rules) == 7  # fixed-size state


def test_reference_derivatives_are_consistent():
    tr = SineTrajectory()
    h = 1e-4
    for t in (0.0, 3.0, 40.0):
        s = tr.sample(t)
        sp, sm = tr.sample(t + h), tr.sample(t - h)
        for k in range(3):
            assert (sp[k] - sm[k]) / (2 * h) == pytest.approx(s[k + 1], rel=1e-5, abs=1e-10)
    assert tr.sample(0.0)[:2] == (0.0, 0.05)
    assert tr.period_s == pytest.approx(62.83, abs=0.01)
    assert ConstantTrajectory(0.2).sample(5.0) == (0.2, 0.0, 0.0, 0.0)
