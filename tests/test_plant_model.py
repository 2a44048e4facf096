"""The plant's physics and the nominal-model coefficients, against the numbers in NOTES.md."""

import dataclasses
import math

import pytest

from firmware_sim.model import NominalModel
from hil.plant.model import Plant, PlantState, dead_zone_d
from hil.plant.params import PlantParams
from hil.plant.supply import ConstantSupply, SinusoidalSupply


def nominal(params=PlantParams()):
    phys = {k: v for k, v in dataclasses.asdict(params).items() if not k.startswith("dead_zone")}
    return NominalModel.from_physical(**phys)


def test_coefficients_match_notes():
    m = nominal()
    assert m.a0 == pytest.approx(28.0, rel=1e-6)
    assert m.a1 == pytest.approx(16837.63, abs=0.01)
    assert m.a2 == pytest.approx(93.733, abs=1e-3)
    assert m.input_gain(0.0, 0.0) == pytest.approx(762.29, abs=0.01)


def test_hydraulic_natural_frequency():
    p = PlantParams()
    wn = math.sqrt(4 * p.bulk_modulus_pa * p.piston_area_m2**2 / (p.total_volume_m3 * p.total_mass_kg))
    assert wn == pytest.approx(129.6, abs=0.05)


def test_input_gain_follows_load_pressure_and_sign():
    m = nominal()
    b0 = m.input_gain(0.0, 1.0)
    # Opening towards a loaded chamber sees a smaller pressure drop, so a smaller gain.
    assert m.input_gain(3.5e6, 1.0) == pytest.approx(b0 * math.sqrt(0.5))
    assert m.input_gain(3.5e6, -1.0) == pytest.approx(b0 * math.sqrt(1.5))
    # Past the supply pressure the drop is floored: finite, positive, never NaN.
    b = m.input_gain(9e6, 1.0)
    assert b > 0 and math.isfinite(b)


@pytest.mark.parametrize("u, d", [(-5.0, -1.1), (-1.1, -1.1), (-0.3, -0.3), (0.0, 0.0), (0.9, 0.9), (3.0, 0.9)])
def test_dead_zone_d(u, d):
    assert dead_zone_d(u, -1.1, 0.9) == d


def test_no_flow_inside_dead_zone():
    plant = Plant(PlantParams(), ConstantSupply(7e6), 1 / 800)
    plant.advance(0.85, 800)  # just inside delta_r: the spool does not open
    assert plant.x == 0.0 and plant.p_load == 0.0
    plant.advance(1.4, 80)
    assert plant.x_dot > 0 and plant.p_load > 0


def test_square_root_guard_at_supply_pressure():
    # Load pressure at and beyond the supply pressure in the direction of flow: no NaN, no flow in.
    p = PlantParams()
    for p_load in (7e6, 7e6 * (1 - 1e-12), 7.5e6):
        plant = Plant(p, ConstantSupply(7e6), 1 / 800, PlantState(0.0, 0.0, p_load))
        plant.advance(10.0, 50)
        assert all(math.isfinite(v) for v in (plant.x, plant.x_dot, plant.p_load))
    # Supply pressure dropping to zero: still finite.
    plant = Plant(p, ConstantSupply(1e-3), 1 / 800, PlantState(0.0, 0.0, 1e6))
    plant.advance(-10.0, 100)
    assert all(math.isfinite(v) for v in plant.state)


def test_acceleration_is_the_force_balance():
    p = PlantParams()
    plant = Plant(p, ConstantSupply(7e6), 1 / 800, PlantState(0.1, 0.02, 2e5))
    x, v, a = plant.sensors()
    assert a == pytest.approx((p.piston_area_m2 * 2e5 - p.viscous_damping_n_s_m * 0.02 - p.load_stiffness_n_m * 0.1)
                              / p.total_mass_kg)


def test_rk4_converges_at_fourth_order():
    # Halving the step shrinks the error against a fine reference about 16-fold.
    def final(dt, t_end=0.2):
        plant = Plant(PlantParams(), SinusoidalSupply(7e6), dt)
        plant.advance(2.0, round(t_end / dt))
        return plant.x_dot

    ref = final(1 / 51200)
    e1 = abs(final(1 / 800) - ref)
    e2 = abs(final(1 / 1600) - ref)
    assert e1 / e2 > 10


def test_supply_profiles():
    assert ConstantSupply(7e6)(123.0) == 7e6
    s = SinusoidalSupply(7e6)
    assert s(0.0) == 7e6
    assert s(math.pi / 2) == pytest.approx(7e6 * 1.2)
    assert s(3 * math.pi / 2) == pytest.approx(7e6 * 0.8)


def test_time_is_exact_on_the_step_grid():
    plant = Plant(PlantParams(), ConstantSupply(7e6), 1 / 800)
    for _ in range(52000):
        plant.advance(0.0, 2)
    assert plant.t == 130.0
