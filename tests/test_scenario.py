"""Scenario files: the shipped ones load, and every kind of bad file is rejected by file, key and problem."""

import pytest

from hil.errors import ScenarioError
from hil.scenario import load_scenario, shipped_scenarios


def test_shipped_scenarios_load():
    assert {"paper-constant", "paper-variable"} <= set(shipped_scenarios())
    const = load_scenario("paper-constant")
    var = load_scenario("paper-variable")
    assert const.supply_profile()(1.0) == 7e6
    assert var.supply_profile()(0.5) != 7e6
    # The firmware knows the nominal P_s even when the true one varies, and never the dead-zone.
    assert var.controller_params().model.supply_pressure_pa == 7e6
    assert var.controller_params().dead_zone_v is None and "-1.1" not in repr(var.controller_params())
    # ... except the inverse law, the upper bound that is given the true dead-zone
    assert var.controller_params("inverse").dead_zone_v == (-1.1, 0.9)
    assert const.steps_per_control == 2


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def reject(path, *fragments):
    with pytest.raises(ScenarioError) as exc:
        load_scenario(str(path))
    msg = str(exc.value)
    assert str(path) in msg
    for f in fragments:
        assert f in msg, msg
    return msg


def test_override_on_a_base(tmp_path):
    p = write(tmp_path, 'base = "paper-constant"\n[run]\nduration_s = 10.0\n')
    s = load_scenario(str(p))
    assert s.spec.run.duration_s == 10.0 and s.spec.plant.total_mass_kg == 250.0


def test_unknown_key(tmp_path):
    p = write(tmp_path, 'base = "paper-constant"\n[plant]\ntotal_mas_kg = 250.0\n')
    reject(p, "plant.total_mas_kg", "unknown key")


def test_unknown_section(tmp_path):
    reject(write(tmp_path, 'base = "paper-constant"\n[valve]\ngain = 1\n'), "valve", "unknown key")


def test_wrong_type(tmp_path):
    p = write(tmp_path, 'base = "paper-constant"\n[plant]\ntotal_mass_kg = "heavy"\n')
    reject(p, "plant.total_mass_kg", "heavy")
    p = write(tmp_path, 'base = "paper-constant"\n[controller]\nlaw = "bangbang"\n', "b.toml")
    reject(p, "controller.law")


def test_missing_value(tmp_path):
    full = load_scenario("paper-constant").source
    with open(full) as f:
        body = f.read().replace("total_mass_kg = 250.0", "")
    reject(write(tmp_path, body), "plant.total_mass_kg", "missing value")


@pytest.mark.parametrize("section, key, value, fragment", [
    ("plant", "total_mass_kg", "-3.0", "greater than 0"),
    ("supply", "pressure_pa", "0.0", "greater than 0"),
    ("supply", "pressure_pa", "-7e6", "greater than 0"),
    ("plant", "dead_zone_left_v", "1.0", "dead_zone_left_v (1.0) must be below dead_zone_right_v"),
    ("plant", "dead_zone_right_v", "-1.1", "must be below"),
    ("plant", "discharge_coefficient", "1.5", "less than or equal to 1"),
    ("run", "control_rate_hz", "300.0", "whole multiple"),
    ("controller", "fuzzy_centres_v", "[0.0, -0.1, 0.5]", "strictly increasing"),
    ("supply", "amplitude", "0.3", "only meaningful"),
])
def test_physically_impossible(tmp_path, section, key, value, fragment):
    p = write(tmp_path, f'base = "paper-constant"\n[{section}]\n{key} = {value}\n')
    reject(p, key, fragment)


def test_not_toml(tmp_path):
    reject(write(tmp_path, "[plant\nmass = 3"), "not valid TOML")


def test_missing_file(tmp_path):
    reject(tmp_path / "nope.toml", "no such scenario file")


def test_unknown_scenario_name():
    with pytest.raises(ScenarioError, match="paper-constant"):
        load_scenario("paper-nonsense")


def test_base_cycle(tmp_path):
    write(tmp_path, 'base = "b.toml"\n', "a.toml")
    write(tmp_path, 'base = "a.toml"\n', "b.toml")
    reject(tmp_path / "a.toml", "cycle")


@pytest.mark.parametrize("section, key, value", [
    ("run", "plant_rate_hz", "inf"), ("plant", "total_mass_kg", "inf"), ("trajectory", "amplitude_m", "nan"),
    ("supply", "pressure_pa", "-inf"), ("initial", "x_m", "nan"), ("sensors.x_ddot", "noise_sd", "inf"),
])
def test_non_finite_values_are_refused_naming_the_key(tmp_path, section, key, value):
    p = write(tmp_path, f'base = "paper-constant"\n[{section}]\n{key} = {value}\n')
    reject(p, f"{section}.{key}: must be a finite number")


def test_an_unknown_key_gets_the_nearest_name(tmp_path):
    p = write(tmp_path, 'base = "paper-constant"\n[plant]\ntotal_mas_kg = 250.0\n')
    reject(p, "plant.total_mas_kg: unknown key (did you mean 'total_mass_kg'?)")
    p = write(tmp_path, 'base = "paper-constant"\n[sensors.x_ddot]\nnoise = 0.1\n', "n.toml")
    reject(p, "sensors.x_ddot.noise: unknown key (did you mean 'noise_sd'?)")


def test_an_unknown_scenario_gets_the_nearest_name():
    with pytest.raises(ScenarioError, match=r"unknown scenario 'paper-constnt' \(did you mean 'paper-constant'\?\)"):
        load_scenario("paper-constnt")


def test_a_bad_base_names_the_file_that_refers_to_it(tmp_path):
    p = write(tmp_path, 'base = "paper-constnt"\n')
    reject(p, f"{p}: base: unknown scenario 'paper-constnt' (did you mean 'paper-constant'?)")
    q = write(tmp_path, 'base = "gone.toml"\n', "q.toml")
    reject(q, f"{q}: base: ", "gone.toml: no such scenario file")
    r = write(tmp_path, 'base = "q.toml"\n', "r.toml")
    reject(r, f"{r}: base: {q}: base: ")
