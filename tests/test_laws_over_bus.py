"""Every law and the sensor model work over the bus as they do in process: a lockstep `hil demo`
matches `hil simulate` with the same law and scenario, up to the DBC's quantisation."""

from __future__ import annotations

import numpy as np
import pytest
from helpers_hil import RERUN_OFF, read_csv, run_hil

pytestmark = pytest.mark.bus

DURATION = 10


def _pair(tmp_path, *extra):
    a, b = tmp_path / "demo.csv", tmp_path / "sim.csv"
    demo = run_hil(["demo", "--lockstep", "--duration", DURATION, "--export", a, *RERUN_OFF, *extra], timeout=120)
    assert demo.returncode == 0, demo
    sim = run_hil(["simulate", "--duration", DURATION, "--export", b, *extra], timeout=120)
    assert sim.returncode == 0, sim
    return read_csv(a), read_csv(b)


@pytest.mark.parametrize("law", ["nocomp", "inverse", "pid"])
def test_a_law_runs_over_the_bus_as_in_process(tmp_path, law):
    demo, sim = _pair(tmp_path, "--law", law)
    fuzzy = _simulate_paper(tmp_path)
    dx = np.max(np.abs(demo["x"] - sim["x"]))
    apart = np.max(np.abs(sim["x"] - fuzzy["x"]))
    print(f"{law}: max |x_demo - x_sim| {dx * 1e6:.3f} um; the same law against fuzzy {apart * 1e3:.3f} mm")
    assert dx < 2e-6  # the sensors' quantisation in the DBC (2 um, 16 um/s, 0.25 mm/s^2)
    assert apart > 200 * dx  # the law chosen is the one that ran
    if law == "nocomp":
        assert np.all(demo["d_hat"] == 0.0)
    if law == "inverse":  # the exact inverse adds a dead-zone edge, or nothing at u_hat - kappa e = 0
        assert set(np.round(demo["d_hat"], 6)) <= {-1.1, 0.0, 0.9}


def _simulate_paper(tmp_path):
    """`hil simulate` of the paper scenario as shipped: the fuzzy law, ideal sensors."""
    path = tmp_path / "fuzzy.csv"
    run = run_hil(["simulate", "--duration", DURATION, "--export", path], timeout=120)
    assert run.returncode == 0, run
    return read_csv(path)


def test_the_plant_node_sends_what_its_sensors_read(tmp_path):
    noisy = tmp_path / "noisy.toml"
    noisy.write_text('base = "paper-constant"\n[sensors]\nseed = 3\n'
                     '[sensors.x_ddot]\nnoise_sd = 0.05\nlag_s = 0.002\n')
    demo, sim = _pair(tmp_path, "--scenario", str(noisy))
    ideal = _simulate_paper(tmp_path)
    dx = np.max(np.abs(demo["x"] - sim["x"]))
    apart = np.max(np.abs(sim["x"] - ideal["x"]))
    print(f"noisy x'': max |x_demo - x_sim| {dx * 1e6:.3f} um; against ideal sensors {apart * 1e6:.1f} um")
    assert dx < 2e-6
    assert apart > 10 * dx
