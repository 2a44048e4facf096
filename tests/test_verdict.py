"""Verdicts for CI: --json writes the figures the table shows, --fail-if turns them into an exit
status (0 pass, 3 a verdict failed, 2 a check that cannot be made)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from hil.verdict import TRACKING, Check, VerdictError, parse_check


def hil(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=300, env={**os.environ, "CI": "1"})


def test_simulate_json_and_verdicts(tmp_path):
    out = tmp_path / "v.json"
    r = hil("simulate", "--json", str(out), "--fail-if", "rms_2nd_mm > 3.6", "--fail-if", "max_2nd_mm >= 20")
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    figs = doc["runs"]["paper-constant"]
    assert figs["rms_2nd_mm"] == pytest.approx(3.503, abs=5e-4)  # the table's figure, in mm
    assert f"{figs['rms_2nd_mm']:.3f}" in r.stdout
    assert doc["verdict"] == "pass" and doc["failed"] == [] and "verdict: pass (2 checks)" in r.stdout
    r = hil("simulate", "--law", "fuzzy", "--law", "nocomp", "--json", str(out), "--fail-if", "rms_2nd_mm > 5")
    assert r.returncode == 3, r.stderr
    doc = json.loads(out.read_text())
    assert [f["run"] for f in doc["failed"]] == ["paper-constant (nocomp)"] and doc["verdict"] == "fail"
    assert "verdict: FAIL paper-constant (nocomp): rms_2nd_mm > 5 (rms_2nd_mm = 15.2" in r.stdout


@pytest.mark.parametrize("expr, message", [
    ("rms > 5", "no figure 'rms' here"),
    ("rms_2nd_mm >> 5", "write FIGURE OP NUMBER"),
    ("deadline_miss_percent > 0.1", "no figure 'deadline_miss_percent' here"),  # simulate has no bus
])
def test_a_check_that_cannot_be_made_is_a_usage_error(expr, message):
    r = hil("simulate", "--duration", "0.1", "--fail-if", expr)
    assert r.returncode == 2 and r.stderr.startswith("error: ") and message in r.stderr


def test_check_parsing_and_nan():
    c = parse_check(" rms_2nd_mm<=1e-3 ", TRACKING)
    assert c == Check(" rms_2nd_mm<=1e-3 ", "rms_2nd_mm", "<=", 1e-3)
    assert c.holds({"rms_2nd_mm": 0.0}) and not c.holds({"rms_2nd_mm": 0.1})
    assert c.holds({"rms_2nd_mm": float("nan")})  # a figure that could not be measured fails
    with pytest.raises(VerdictError):
        parse_check("u_min_v < x", TRACKING)


def test_demo_timing_verdicts(tmp_path):
    out = tmp_path / "d.json"
    r = hil("demo", "--lockstep", "--duration", "3", "--rerun", "off", "--json", str(out),
            "--fail-if", "deadline_misses > 0", "--fail-if", "watchdog_trips > 0")
    assert r.returncode == 0, r.stdout + r.stderr
    figs = json.loads(out.read_text())["runs"]["demo"]
    assert figs["deadline_misses"] == 0 and figs["watchdog_trips"] == 0 and figs["rejected_frames_plant"] == 0
    assert figs["latency_p50_us"] == pytest.approx(0.0, abs=1e-6)  # lockstep, no modelled latency
    r = hil("demo", "--lockstep", "--duration", "3", "--rerun", "off", "--latency", "1.9",
            "--fail-if", "latency_p50_us > 1000")
    assert r.returncode == 3 and "verdict: FAIL demo: latency_p50_us > 1000" in r.stdout


def test_report_json_equals_the_simulate_json_of_the_same_run(tmp_path):
    rrd, a, b = tmp_path / "s.rrd", tmp_path / "sim.json", tmp_path / "rep.json"
    r = hil("simulate", "--duration", "130", "--rerun", f"save={rrd}", "--json", str(a))
    assert r.returncode == 0, r.stderr
    r = hil("report", str(rrd), "--json", str(b), "--fail-if", "rms_2nd_mm > 3.6")
    assert r.returncode == 0, r.stdout + r.stderr
    sim, rep = json.loads(a.read_text())["runs"]["paper-constant"], json.loads(b.read_text())["runs"]["s"]
    for key, value in sim.items():
        assert rep[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
