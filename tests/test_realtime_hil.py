"""The real-time loop as hardware would see it, with real processes on the default bus.

- A controller stopped for 100 ms in a real-time demo: the joined export still tells the truth
  (its tracking error equals the plant's own x against x_d).
- ``hil plant`` and ``hil controller`` started alone, in either order, at phases across a plant
  period: no phase locks them into deadline misses, and the firmware tracks as in lockstep.
- A controller written here, with only python-can, cantools and the DBC, on its own clock: the
  plant applies what it sends.
- Lockstep ``--latency L``: each command takes effect L after its sample, inside the plant step.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers_hil import (
    DBC,
    RERUN_OFF,
    Node,
    child_pids,
    env,
    fresh_port,
    kill_group,
    load_summaries,
    read_csv,
    rms_error,
    run_hil,
    start_hil,
)

from hil.join import plant_tracking_rms, reference_offset
from hil.scenario import load_scenario

pytestmark = pytest.mark.bus

H, T = 1.25e-3, 2.5e-3
TRAJECTORY = load_scenario("paper-constant").trajectory()
REFERENCE_S = 20.0


# ------------------------------------------------------------------------- a stopped controller


def test_a_stopped_controller_leaves_the_joined_figures_true(tmp_path):
    duration, stop_at = 12.0, 6.0
    run_dir, csv = tmp_path / "summaries", tmp_path / "run.csv"
    with open(tmp_path / "out", "w") as out, open(tmp_path / "err", "w") as err:
        demo = start_hil(["demo", "--duration", duration, "--export", csv, "--summary-dir", run_dir, *RERUN_OFF],
                         out, err)
    try:
        deadline = time.monotonic() + 60
        while not (ctrl := [pid for pid, args in child_pids(demo.pid).items() if " controller " in args]):
            assert time.monotonic() < deadline and demo.poll() is None, (tmp_path / "err").read_text()
            time.sleep(0.05)
        time.sleep(stop_at)  # the loop started a second or so after the process: the stop falls mid-run
        os.kill(ctrl[0], signal.SIGSTOP)
        time.sleep(0.1)
        os.kill(ctrl[0], signal.SIGCONT)
        demo.wait(120)
    finally:
        kill_group(demo)
    assert demo.returncode == 0, (tmp_path / "out").read_text() + (tmp_path / "err").read_text()
    summaries = load_summaries(run_dir)
    p, c = summaries["plant"], summaries["controller"]
    # the stop happened: the plant closed the valve and reopened it, the controller skipped its periods
    assert len(p["watchdog_trips"]) >= 1 and p["watchdog_recoveries"] >= 1, p["watchdog_trips"]
    assert c["skipped_periods"] >= 30, c["skipped_periods"]
    joined = read_csv(csv)
    rms_joined = rms_error(joined, 0.0, duration)
    plant = dict(np.load(run_dir / "plant.npz"))
    offset = reference_offset(p, c)
    rms_plant = plant_tracking_rms(plant, offset, TRAJECTORY, joined["t"][0], joined["t"][-1] + T)
    print(f"RMS of the joined export {rms_joined * 1e3:.4f} mm, of the plant's record at every step "
          f"{rms_plant * 1e3:.4f} mm; controller skipped {c['skipped_periods']} periods, watchdog trips "
          f"{[round(t['t'], 3) for t in p['watchdog_trips']]}")
    assert rms_joined == pytest.approx(rms_plant, rel=0.01)
    # the joined rows are the plant's own samples: x at each row is the plant's x at that instant
    t_plant = plant["t"] - offset
    idx = np.searchsorted(t_plant, joined["t"] - 0.5 * H)  # the nearest step (the CSV keeps 9 digits)
    np.testing.assert_allclose(joined["x"], plant["x"][idx], rtol=0, atol=1e-8)


# ------------------------------------------------------------------------- nodes started alone


def _alone(tmp_path, trigger: str, first: str, offset_ms: float, lockstep_reference):
    """Plant and controller started by separate commands a second apart, ``first`` first; the
    controller's own clock starts ``offset_ms`` into a plant period (timer: its first tick)."""
    port = fresh_port()
    plant = Node("plant", port, REFERENCE_S + 1.5, tmp_path)
    ctrl = Node("controller", port, REFERENCE_S, tmp_path,
                ["--trigger", trigger, "--export", tmp_path / "ctrl.csv"])
    try:
        plant.wait_ready()
        ctrl.wait_ready()
        t0 = time.perf_counter() + 0.3
        plant_at, ctrl_at = (t0, t0 + 1.0) if first == "plant" else (t0 + 1.0, t0)
        ctrl_at += offset_ms * 1e-3  # 1 s is 800 plant periods: the phase is the offset
        for node, at in sorted(((plant, plant_at), (ctrl, ctrl_at)), key=lambda na: na[1]):
            node.start(at)
        for node in (ctrl, plant):
            assert node.wait(REFERENCE_S + 60) == 0, node.stderr()
    finally:
        ctrl.kill()
        plant.kill()
    p, c = plant.summary(), ctrl.summary()
    fw = read_csv(tmp_path / "ctrl.csv")
    rms_fw, rms_ls = rms_error(fw, 5.0, REFERENCE_S), rms_error(lockstep_reference, 5.0, REFERENCE_S)
    lat, age = p["latency_s"], c["sample_age_s"]
    print(f"{trigger}-triggered, {first} first, offset {offset_ms} ms: misses {p['deadline_misses']} of "
          f"{p['control_periods']} ({p['deadline_misses_in_stalls']} in stalls); latency p50 {lat['p50'] * 1e6:.0f} us "
          f"p99 {lat['p99'] * 1e6:.0f} us; sample age p50 {age['p50'] * 1e6:.0f} us; firmware-view RMS 5..20 s "
          f"{rms_fw * 1e3:.4f} mm, lockstep {rms_ls * 1e3:.4f} mm (ratio {rms_fw / rms_ls:.4f})")
    return p, c, rms_fw / rms_ls


@pytest.mark.parametrize("trigger, first, offset_ms", [
    ("timer", "plant", 0.0), ("timer", "controller", 0.3), ("timer", "plant", 0.625), ("timer", "controller", 0.9),
    ("sample", "controller", 0.0), ("sample", "plant", 0.625),
])
def test_nodes_started_alone_work_at_any_phase(tmp_path, trigger, first, offset_ms, lockstep_reference):
    p, c, ratio = _alone(tmp_path, trigger, first, offset_ms, lockstep_reference)
    # A phase that locks the nodes into missing gave 98 % misses, every command late: the median
    # latency past a control period. The host's noise makes bursts of misses outside the stalls it
    # is seen in, a few percent in its noisy hours, never most periods; the miss rate the product
    # reaches is a benchmark's figure (docs/benchmarks.md), not this test's.
    assert p["latency_s"]["p50"] < T
    assert p["deadline_misses"] - p["deadline_misses_in_stalls"] < 0.05 * p["control_periods"]
    assert p["control_periods"] == pytest.approx(REFERENCE_S / T, rel=0.002)
    assert c["steps"] >= 0.99 * REFERENCE_S / T
    assert abs(ratio - 1) <= 0.05
    if trigger == "timer":  # the sample's age is the phase between the clocks: up to one sensor period
        assert c["sample_age_s"]["p50"] <= H + 0.25e-3


# ------------------------------------------------------------------------- a controller from outside


def test_a_controller_written_elsewhere_drives_the_plant(tmp_path):
    port = fresh_port()
    duration = 8.0  # the plant's: the outside controller runs until the plant is silent
    plant = Node("plant", port, duration, tmp_path)
    log = tmp_path / "sent.json"
    with open(tmp_path / "outside.err", "w") as err:
        outside = subprocess.Popen([sys.executable, os.path.join(os.path.dirname(__file__), "outside_controller.py"),
                                    str(DBC), str(port), str(duration + 30), str(log)],
                                   stdout=subprocess.PIPE, stderr=err, text=True, env=env(), start_new_session=True)
    try:
        assert outside.stdout.readline().strip() == "ready"
        plant.wait_ready()
        plant.start(None)
        assert plant.wait(duration + 60) == 0, plant.stderr()
        outside.wait(30)
    finally:
        kill_group(outside)
        plant.kill()
    sent = np.array(json.loads(log.read_text()))
    p, rec = plant.summary(), plant.step_log()
    print(f"outside controller sent {len(sent)} commands; plant received {p['commands']}, misses "
          f"{p['deadline_misses']} of {p['control_periods']}, latency p50 {p['latency_s']['p50'] * 1e6:.0f} us")
    assert p["bus"]["codec"]["rejected"] == 0, p["bus"]["codec"]
    # the plant took every command in, in order, at the voltage sent, and answered to its sample
    n = p["commands"]
    end = p["origin_s"] + p["sim_time_s"]  # the plant's last step, on the shared clock
    assert n <= len(sent) and np.all(sent[n:, 0] > end - 3e-3), "a command sent in the run was not taken in"
    np.testing.assert_allclose(rec["command_u"], sent[:n, 1], atol=1e-9)
    np.testing.assert_array_equal(rec["command_echo"], sent[:n, 2])
    assert p["commands_unmatched"] == 0
    # the applied voltage follows them: at each step's end it is the newest command that took effect by then
    ends = (np.arange(len(rec["t"])) + 1) * H  # as the plant computes a step's end
    newest = np.searchsorted(rec["command_t"], ends, side="left") - 1
    live = newest >= 0
    assert live.mean() > 0.8
    np.testing.assert_allclose(rec["u"][live], rec["command_u"][newest[live]], atol=1e-12)
    assert np.ptp(rec["u"][live]) > 1.0  # it moved the valve, not a constant
    # The misses mean the same whoever sends: those the plant counted are the sender's own late
    # sends (by its clock), but for a gap that the transport's jitter moves across the 3.5 ms line.
    own = _misses(np.diff(sent[:n, 0]))
    print(f"misses: {p['deadline_misses']} counted by the plant, {own} in the outside controller's own send times")
    assert abs(p["deadline_misses"] - own) <= 2 + 0.001 * n
    assert p["deadline_misses"] - own < 0.0025 * p["control_periods"]


def _misses(gaps: np.ndarray, tolerance: float = 1e-3) -> int:
    """Control periods without a command in these gaps, as hil.nodes.command_timing counts them."""
    return int(np.maximum(np.ceil((gaps - tolerance) / T - 1e-9) - 1, 0).sum())


# ------------------------------------------------------------------------- the latency model


@pytest.mark.parametrize("latency_ms", [0.5, 1.9, 5.0])
def test_lockstep_latency_takes_effect_after_the_sample_inside_the_step(tmp_path, latency_ms):
    run = run_hil(["demo", "--lockstep", "--latency", latency_ms, "--duration", 2, "--summary-dir", tmp_path,
                   *RERUN_OFF], timeout=120)
    assert run.returncode == 0, run
    p = load_summaries(tmp_path)["plant"]
    rec = dict(np.load(tmp_path / "plant.npz"))
    L = latency_ms * 1e-3
    np.testing.assert_allclose(rec["command_t"] - rec["command_t_sample"], L, rtol=0, atol=1e-12)
    assert p["latency_s"]["min"] == pytest.approx(L) and p["latency_s"]["max"] == pytest.approx(L)
    assert p["deadline_misses"] == 0
    # each step ends with the newest command that took effect by its end: the split is inside the step
    ends = (np.arange(len(rec["t"])) + 1) * H  # as the plant computes a step's end
    newest = np.searchsorted(rec["command_t"], ends, side="left") - 1
    live = newest >= 0
    np.testing.assert_array_equal(rec["u"][live], rec["command_u"][newest[live]])
    assert np.all(rec["u"][~live] == 0.0)  # before the first command took effect: closed
    first = rec["command_t"][0]
    assert first == pytest.approx(L) and (rec["t"][~live] + H <= first + 1e-12).all()
