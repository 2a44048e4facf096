"""A saved recording of a two-process HIL run, read back with Rerun's own reader.

Every expected entity is there, from both nodes, in one recording with the blueprint, and its
values equal the CSV the same run exported; ``hil report`` regenerates the metrics and figures.
"""

import csv
import os
import subprocess
import sys

import numpy as np
import pytest
from figures import assert_series_drawn

from hil.telemetry import read_recording
from hil.telemetry.blueprint import (
    CONTROLLER_ENTITIES,
    CONTROLLER_STATE,
    PLANT_ENTITIES,
    PLANT_STATE,
)

pytestmark = pytest.mark.bus

ENV = dict(os.environ, CI="1")


def hil(*args, cwd=None, timeout=180):
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=timeout, env=ENV)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    r = hil("demo", "--lockstep", "--duration", "8", "--rerun", f"save={d / 'run.rrd'}",
            "--export", str(d / "run.csv"), cwd=d)
    assert r.returncode == 0, r.stderr
    with open(d / "run.csv") as f:
        rows = list(csv.DictReader(f))
    csv_cols = {k: np.array([float(row[k]) for row in rows]) for k in rows[0]}
    return d, read_recording(d / "run.rrd"), csv_cols, r


def test_one_recording_from_both_nodes(run):
    _, rec, _, r = run
    assert len(rec.recording_ids) == 1
    assert rec.application_id == "ehs_hil"
    assert rec.has_blueprint
    for entity in (*PLANT_ENTITIES, *CONTROLLER_ENTITIES):
        assert entity in rec, f"{entity} missing from the recording"
    assert rec.texts[PLANT_STATE][-1][1] == "Stopped"
    assert "Running" in [text for _, text in rec.texts[CONTROLLER_STATE]]
    assert "rerun " in r.stderr + r.stdout  # tells the user how to open the file


def _at(rec, entity, t_s):
    t, v = rec[entity]
    want = np.round(t_s * 1e9).astype(np.int64)
    idx = np.searchsorted(t, want)
    assert np.array_equal(t[idx], want), f"{entity}: no sample at some control step"
    return v[idx]


@pytest.mark.parametrize("column, entity", [
    ("x", "/plant/position/x"), ("d", "/plant/valve/d_true"), ("x_dot", "/plant/velocity/x_dot"),
    ("p_l", "/plant/load/P_L"), ("x_d", "/controller/reference/x_d"), ("u", "/controller/command/u"),
    ("d_hat", "/controller/estimate/d_hat"), ("u_hat", "/controller/estimate/u_hat"), ("e", "/controller/error/e"),
])
def test_values_equal_the_csv(run, column, entity):
    _, rec, cols, _ = run
    got = _at(rec, entity, cols["t"])
    np.testing.assert_allclose(got, cols[column], rtol=1e-7, atol=1e-12)


def test_sim_time_is_exact_nanoseconds(run):
    _, rec, cols, _ = run
    t, _ = rec["/controller/command/u"]
    assert len(t) == len(cols["t"]) == 3200
    assert np.all(np.diff(t) == 2_500_000)  # 400 Hz, exact on the nanosecond
    tp, _ = rec["/plant/position/x"]
    assert np.all(np.diff(tp) == 1_250_000)


def test_report_regenerates_figures_and_metrics(run, tmp_path):
    d, _, cols, _ = run
    r = hil("report", str(d / "run.rrd"), "--plots", str(tmp_path), "--export", str(tmp_path / "again.csv"))
    assert r.returncode == 0, r.stderr
    assert "RMS 1st [mm]" in r.stdout
    assert sorted(p.name for p in tmp_path.glob("*.png")) == [
        "run-control.png", "run-deadzone.png", "run-error.png", "run-tracking.png"]
    for p in tmp_path.glob("*.png"):
        assert_series_drawn(p)
    with open(tmp_path / "again.csv") as f:
        again = list(csv.DictReader(f))
    x = np.array([float(row["x"]) for row in again])
    np.testing.assert_allclose(x, cols["x"], rtol=1e-7)


def test_report_on_a_bad_file_is_an_error(tmp_path):
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"not a recording")
    r = hil("report", str(bad))
    assert r.returncode == 1 and r.stderr.startswith("error: ") and "Traceback" not in r.stderr


def test_report_of_a_real_time_run_equals_its_export(tmp_path):
    """In real time the controller's reference time is its own (it starts with its first sample)
    and its periods skip or hold; the report joins the recording's rows by the sample each period
    used, as the demo joins the nodes' step logs, so both give the same run record."""
    r = hil("demo", "--duration", "6", "--rerun", f"save={tmp_path / 'rt.rrd'}", "--export", str(tmp_path / "demo.csv"),
            cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rep = hil("report", str(tmp_path / "rt.rrd"), "--export", str(tmp_path / "report.csv"))
    assert rep.returncode == 0, rep.stderr
    demo, again = (np.genfromtxt(tmp_path / f, delimiter=",", names=True) for f in ("demo.csv", "report.csv"))
    assert len(demo) == len(again) >= 0.98 * 6 / 2.5e-3
    for name in demo.dtype.names:
        np.testing.assert_array_equal(again[name], demo[name], err_msg=name)
    assert np.all(np.diff(demo["t"]) > 0)  # one row per period, in time order
