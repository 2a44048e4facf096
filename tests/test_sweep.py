"""`hil sweep`: the spec is checked as strictly as a scenario, the draws depend on the seed only,
the outputs agree with each other, and the chunks give the same rows wherever they run."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest

from hil.sweep.spec import SweepError, draw_values, load_sweep, run_scenarios, shipped_sweeps


def hil(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=600)


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, message", [
    ('laws = ["fuzzy"]\n[grid]\n"plant.total_mas_kg" = [1.0]\n',
     "grid.plant.total_mas_kg: plant.total_mas_kg is not a scenario key"),
    ('[grid]\n"plant" = [1.0]\n', "grid.plant: names a table, not a value"),
    ('[grid]\n"plant.total_mass_kg" = []\n', "grid.plant.total_mass_kg: must be a non-empty list"),
    ('[grid]\n"plant.total_mass_kg" = [nan]\n', "grid.plant.total_mass_kg: must be a finite number"),
    ('laws = ["fuzy"]\n[grid]\n"plant.total_mass_kg" = [1.0]\n',
     "laws: must be a list of fuzzy, nocomp, inverse, pid"),
    ('lawz = ["fuzzy"]\n', "unknown key(s) lawz"),
    ('[random]\nruns = 10\n"plant.total_mass_kg" = { triangular = [1, 2] }\n',
     "random.plant.total_mass_kg: unknown or missing distribution"),
    ('[random]\nruns = 10\n"plant.total_mass_kg" = { uniform = [3, 2] }\n', "uniform: low must be below high"),
    ('[random]\nruns = 10\n"plant.total_mass_kg" = { normal = [250, -1] }\n', "the sd must be positive"),
    ('[random]\nruns = 10\n"plant.total_mass_kg" = { percent = 120 }\n', "percent: must be between 0 and 100"),
    ('[random]\nruns = 0\n"plant.total_mass_kg" = { percent = 20 }\n',
     "random.runs: must be a whole number of draws >= 1"),
    ('[random]\nruns = 5\n"plant.total_mass_kg" = 3.0\n', "random.plant.total_mass_kg: give a distribution table"),
    ('base = "paper-constnt"\n[grid]\n"plant.total_mass_kg" = [1.0]\n', "base: unknown scenario 'paper-constnt'"),
    ('description = "x"\n', "nothing to sweep"),
    ('[grid\n', "not valid TOML"),
])
def test_a_bad_spec_is_refused_naming_the_file_and_key(tmp_path, text, message):
    p = write(tmp_path, text)
    with pytest.raises(SweepError) as exc:
        run_scenarios(spec := load_sweep(str(p)), draw_values(spec))
    assert str(p) in str(exc.value) and message in str(exc.value)


def test_an_impossible_run_is_refused_with_its_values(tmp_path):
    p = write(tmp_path, '[grid]\n"plant.dead_zone_left_v" = [-1.0, 0.95]\n')
    spec = load_sweep(str(p))
    with pytest.raises(SweepError, match=r"run 1 \(plant.dead_zone_left_v = 0.95\): plant: dead_zone_left_v \(0.95\) "
                                         r"must be below dead_zone_right_v \(0.9\)"):
        run_scenarios(spec, draw_values(spec))


def test_the_cli_says_error_not_traceback(tmp_path):
    r = hil("sweep", str(write(tmp_path, '[grid]\n"plant.mass" = [1.0]\n')))
    assert r.returncode == 1 and r.stderr.startswith("error: ") and "Traceback" not in r.stderr
    r = hil("sweep", "no-such-sweep")
    assert r.returncode == 1 and "one of: dead-zone-grid" in r.stderr


def test_draws_depend_on_the_seed_alone():
    spec = load_sweep("monte-carlo")
    a, b = draw_values(spec), draw_values(spec)
    assert a == b and len(a) == 1000
    masses = [v["plant.total_mass_kg"] for v in a]
    assert 200.0 <= min(masses) < 202.0 and 298.0 < max(masses) <= 300.0  # +-20 % of 250 kg, uniform
    left = [v["plant.dead_zone_left_v"] for v in a]
    assert min(left) >= -1.65 and max(left) <= -0.55
    scenarios = run_scenarios(spec, a)
    # the firmware keeps the paper's nominal model while the plant varies
    assert {s.controller_params().model.mass_kg for s in scenarios} == {250.0}
    assert {s.controller_params().model.supply_pressure_pa for s in scenarios} == {7e6}
    assert len({s.spec.sensors.seed for s in scenarios}) == 1000


def test_every_shipped_spec_loads_and_validates():
    sizes = {}
    for name in shipped_sweeps():
        spec = load_sweep(name)
        sizes[name] = (len(run_scenarios(spec, draw_values(spec))), spec.laws)
    assert sizes["dead-zone-grid"] == (400, ("fuzzy", "nocomp", "inverse", "pid"))
    assert sizes["monte-carlo"] == (1000, ("fuzzy", "pid"))
    assert sizes["sensor-noise"][1] == ("fuzzy", "nocomp", "inverse", "pid")
    assert sizes["tuning-grid"][0] == 180


SMALL = '''base = "paper-constant"
laws = ["fuzzy", "pid"]
duration_s = 20.0
[grid]
"plant.dead_zone_left_v" = [-1.5, -0.5]
"plant.dead_zone_right_v" = [0.5, 1.5]
"trajectory.angular_frequency_rad_s" = [1.0]  # a period of 6.3 s: the 2nd ends at 12.6 s
[random]
runs = 2
seed = 3
"plant.total_mass_kg" = { percent = 20 }
'''


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_sweep_outputs_agree_and_match_the_scalar_runs(tmp_path):
    spec_path = write(tmp_path, SMALL)
    r = hil("sweep", str(spec_path), "--out", str(tmp_path / "out"), "--spec-rms", "4")
    assert r.returncode == 0, r.stderr
    rows = _rows(tmp_path / "out" / "runs.csv")
    assert len(rows) == 2 * 2 * 2 * 2  # 4 grid points x 2 draws x 2 laws
    assert list(rows[0])[:6] == ["run", "law", "plant.dead_zone_left_v", "plant.dead_zone_right_v",
                                 "trajectory.angular_frequency_rad_s", "plant.total_mass_kg"]
    assert all(x["diverged"] == "False" and float(x["rms_2nd_m"]) > 0 for x in rows)
    whole = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert (whole["spec"], whole["runs"]) == (str(spec_path), 8)
    assert whole["base"] == "paper-constant"
    summary = whole["laws"]
    for law in ("fuzzy", "pid"):
        rms = sorted(float(x["rms_2nd_m"]) for x in rows if x["law"] == law)
        assert summary[law]["runs"] == 8
        assert summary[law]["rms_2nd_worst_m"] == pytest.approx(rms[-1], rel=1e-8)
        assert summary[law]["within_spec_fraction"] == sum(v <= 4e-3 for v in rms) / 8
        assert f"{summary[law]['rms_2nd_median_m'] * 1e3:.3f}" in r.stdout
    # a row is the scalar run of its scenario and law
    from hil.metrics import compute_metrics
    from hil.simulate import run_in_process

    spec = load_sweep(str(spec_path))
    scenarios = run_scenarios(spec, draw_values(spec))
    for row in (rows[0], rows[-1]):
        s = scenarios[int(row["run"])]
        assert s.plant_params.dead_zone_left_v == float(row["plant.dead_zone_left_v"])
        m = compute_metrics(run_in_process(s, 20.0, law=row["law"]), s.trajectory().period_s)
        assert float(row["rms_2nd_m"]) == pytest.approx(m.rms_second_m, rel=1e-8)
    for png in ("rms-ecdf.png", "worst-tracking.png"):
        assert (tmp_path / "out" / png).stat().st_size > 10_000


def test_a_two_key_grid_gets_a_heatmap(tmp_path):
    text = SMALL.split("[random]")[0].replace('"trajectory.angular_frequency_rad_s" = [1.0]', "")
    spec_path = write(tmp_path, text.replace("duration_s = 20.0", "duration_s = 2.0"))
    r = hil("sweep", str(spec_path), "--out", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "rms-heatmap.png").stat().st_size > 10_000


@pytest.mark.parametrize("where", [["--workers", "2"], ["--dask", "local", "--workers", "2"]])
def test_chunks_elsewhere_give_the_same_rows(tmp_path, where):
    spec_path = write(tmp_path, SMALL.replace("duration_s = 20.0", "duration_s = 3.0"))
    here = hil("sweep", str(spec_path), "--out", str(tmp_path / "here"), "--no-plots")
    there = hil("sweep", str(spec_path), "--out", str(tmp_path / "there"), "--no-plots", "--chunk", "3", *where)
    assert here.returncode == 0 and there.returncode == 0, there.stderr
    assert _rows(tmp_path / "here" / "runs.csv") == _rows(tmp_path / "there" / "runs.csv")
