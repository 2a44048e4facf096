"""``hil simulate`` end to end through the console script."""

import csv
import subprocess
import sys

import pytest
from figures import assert_series_drawn


def hil(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=300)


def test_simulate_exports_plots_and_table(tmp_path):
    r = hil("simulate", "--scenario", "paper-constant", "--duration", "20", "--law", "fuzzy", "--law", "nocomp",
            "--export", str(tmp_path / "run.csv"), "--plots", str(tmp_path / "plots"))
    assert r.returncode == 0, r.stderr
    assert "RMS 2nd [mm]" in r.stdout and "paper-constant (nocomp)" in r.stdout
    with open(tmp_path / "run.paper-constant.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8000
    for col in ("t", "x", "x_d", "u", "d_hat", "d"):
        assert col in rows[0]
    assert float(rows[-1]["t"]) == pytest.approx(19.9975)
    # Outside the dead-zone the true d is one of its edges.
    assert {round(float(r["d"]), 6) for r in rows if abs(float(r["u"])) > 1.2} <= {0.9, -1.1}
    pngs = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert pngs == ["paper-constant-control.png", "paper-constant-deadzone.png", "paper-constant-error.png",
                    "paper-constant-tracking.png"]
    for p in pngs:  # each panel draws its series, not just axes and a legend
        assert_series_drawn(tmp_path / "plots" / p)


def test_single_run_export_uses_the_given_path(tmp_path):
    r = hil("simulate", "--duration", "1", "--law", "nocomp", "--export", str(tmp_path / "a.csv"))
    assert r.returncode == 0, r.stderr
    with open(tmp_path / "a.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 400 and all(float(r["d_hat"]) == 0.0 for r in rows)


def test_bad_scenario_is_an_error_not_a_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('base = "paper-constant"\n[plant]\ntotal_mass_kg = -1.0\n')
    r = hil("simulate", "--scenario", str(bad))
    assert r.returncode == 1
    assert r.stderr.startswith("error: ") and "plant.total_mass_kg" in r.stderr
    assert "Traceback" not in r.stderr


def test_bad_duration_is_a_usage_error():
    r = hil("simulate", "--duration", "-3")
    assert r.returncode == 2 and "positive" in r.stderr
