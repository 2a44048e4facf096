"""Node faults over the bus: one node SIGKILLed mid-run, the other goes fail-safe and finishes.

Both nodes are started by hand, like ``hil demo`` does (same fresh port, ``--sync-stdin``, one
start time), in real time. Before the fault, a watchdog trip or fail-safe must be followed by the
loop running again; in the host-stall test it is accepted only where a node's own summary shows a
stall. The two stalls made with SIGSTOP must be told as the host's (the loop thread's CPU time stood
still through them: hil.timing.stall_record). The short stalls this VM adds by itself are not
sorted: its hypervisor takes the CPU without the guest kernel accounting it as steal, so for the
loop thread's clock that time ran as if the loop had worked through it.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
from helpers_hil import excused_failsafes, excused_trips, fresh_port, host_stall_near, sleep_until, start_pair

pytestmark = pytest.mark.bus

DURATION_S = 4.0
KILL_AT_S = 2.0
PLANT_DT = 1.25e-3
#: SCHED_FIFO for both nodes: the faults tested are the kill and the stall, not a neighbour taking
#: the CPU from a node for 10 ms (which would trip the watchdog or go fail-safe as well)
RT = ["--realtime-priority"]
CONTROL_DT = 2.5e-3


def _run_pair(tmp_path, duration, during):
    """Both nodes on a fresh port for ``duration`` s, ``during(ctrl, plant, epoch)`` meanwhile;
    returns (controller, plant)."""
    ctrl, plant, epoch = start_pair(fresh_port(), duration, tmp_path, RT, RT)
    try:
        during(ctrl, plant, epoch)
    finally:
        for node in (ctrl, plant):
            try:
                node.wait(60)
            finally:
                node.kill()
    return ctrl, plant


def test_controller_killed_plant_watchdog_closes_valve(tmp_path):
    def kill_controller(ctrl, plant, epoch):
        sleep_until(epoch + KILL_AT_S)
        os.kill(ctrl.pid, signal.SIGKILL)

    ctrl, plant = _run_pair(tmp_path, DURATION_S, kill_controller)
    assert ctrl.proc.returncode == -signal.SIGKILL
    assert plant.proc.returncode == 0, plant.stderr()

    rep = plant.summary()
    print("plant summary:", {k: v for k, v in rep.items() if k != "bus"})
    assert rep["exit_status"] == 0 and rep["error"] is None
    assert rep["steps"] == round(DURATION_S / PLANT_DT), "the plant did not run to its end"
    *earlier, trip = rep["watchdog_trips"]
    assert rep["watchdog_recoveries"] == len(earlier)  # a trip before the kill (the host) ended in time
    assert KILL_AT_S - 0.5 < trip["t"] < KILL_AT_S + 0.5, trip
    states = [s for _, s in rep["state_changes"]]
    assert states[-1] == "Stopped" and states[-2] == "FailSafe", rep["state_changes"]

    rec = plant.step_log()
    t, u = rec["t"], rec["u"]
    assert len(t) == rep["steps"]
    t_last = rec["command_t"][-1]  # when the last command took effect
    # the valve closes 4 control periods (10 ms) after it, at that instant inside the plant step
    assert trip["t"] == pytest.approx(t_last + 10e-3, abs=1e-9), (t_last, trip)
    assert trip["since_last_command_ms"] == pytest.approx(10.0, abs=1e-6)
    assert dict(rep["state_changes"])[trip["t"]] == "FailSafe"
    after = t + PLANT_DT > trip["t"]  # the steps that end after the trip: u is the voltage at a step's end
    print(f"last command at t = {t_last:.5f} s, trip at t = {trip['t']:.5f} s, "
          f"{after.sum()} steps with the valve closed")
    assert after.sum() > 0.25 * len(t)  # the plant ran on for most of the remaining time
    assert np.all(u[after] == 0.0), u[after][u[after] != 0.0][:10]
    # before the kill the valve was driven
    assert np.any(u[t < t_last] != 0.0)


def test_plant_killed_controller_goes_failsafe(tmp_path):
    def kill_plant(ctrl, plant, epoch):
        sleep_until(epoch + KILL_AT_S)
        os.kill(plant.pid, signal.SIGKILL)

    ctrl, plant = _run_pair(tmp_path, DURATION_S, kill_plant)
    assert plant.proc.returncode == -signal.SIGKILL
    assert ctrl.proc.returncode == 0, ctrl.stderr()

    rep = ctrl.summary()
    print("controller summary:", {k: v for k, v in rep.items() if k != "bus"})
    assert rep["exit_status"] == 0 and rep["error"] is None
    # to the end of its reference time (which starts with its first sample), a period at a time: a
    # sample-triggered period may come early or late with its frame, or be skipped in a host stall
    assert rep["sim_time_s"] >= DURATION_S - 2 * CONTROL_DT, "it did not run to its end"
    assert abs(rep["steps"] + rep["skipped_periods"] - DURATION_S / CONTROL_DT) <= 0.01 * DURATION_S / CONTROL_DT
    changes = rep["state_changes"]
    states = [s for _, s in changes]
    assert states[-1] == "Stopped" and states[-2] == "FailSafe", changes
    t_failsafe = changes[-2][0]
    earlier = [t for t, s in changes[:-2] if s == "FailSafe"]
    assert rep["stale_sensor_events"] == 1 + len(earlier)
    assert all(changes[i + 1][1] == "Running" for i, (t, s) in enumerate(changes[:-2]) if s == "FailSafe")
    assert KILL_AT_S - 0.5 < t_failsafe < KILL_AT_S + 0.5, changes

    rec = ctrl.step_log()
    t, u, fresh = rec["t"], rec["u"], rec["fresh"]
    last = int(np.flatnonzero(fresh > 0)[-1])
    t_last = t[last]
    # fail-safe after 4 control periods without a sample (the default --stale-after)
    assert t_failsafe <= t_last + 4 * CONTROL_DT + 1e-9, (t_last, t_failsafe)
    after = t >= t_failsafe - 1e-9
    print(f"last fresh sample at t = {t_last:.4f} s, fail-safe at t = {t_failsafe:.4f} s, "
          f"{after.sum()} periods at the fail-safe voltage")
    assert after.sum() > 0.25 * len(t)
    assert np.all(u[after] == 0.0), u[after][u[after] != 0.0][:10]
    assert np.any(u[t < t_last] != 0.0)


def test_host_stall_trips_no_watchdog(tmp_path):
    """Both nodes frozen together for 60 ms (SIGSTOP/SIGCONT), as in a VM stall, twice: the plant
    holds the voltage through the skipped steps, no watchdog trip, no fail-safe on either side."""
    def stall_both(ctrl, plant, epoch):
        for at in (1.0, 2.0):
            sleep_until(epoch + at)
            os.kill(plant.pid, signal.SIGSTOP)
            os.kill(ctrl.pid, signal.SIGSTOP)
            time.sleep(0.06)
            os.kill(plant.pid, signal.SIGCONT)
            os.kill(ctrl.pid, signal.SIGCONT)

    ctrl, plant = _run_pair(tmp_path, 3.0, stall_both)
    assert plant.proc.returncode == 0, plant.stderr()
    assert ctrl.proc.returncode == 0, ctrl.stderr()
    p, c = plant.summary(), ctrl.summary()
    print(f"plant skipped {p['skipped_steps']} steps, controller {c['skipped_periods']} periods; "
          f"plant deadline misses {p['deadline_misses']} ({p['deadline_misses_in_stalls']} in stalls); "
          f"host stalls: plant {p['host_stalls_s']}, controller {c['host_stalls_s']}; "
          f"own: {p['own_stalls_s']}, {c['own_stalls_s']}")
    assert p["skipped_steps"] >= 2 * 40  # the stalls happened: 2 x 60 ms at 1.25 ms
    # each node told the stall for the host's: its loop's CPU time stood still through it
    for rep in (p, c):
        for at in (1.0, 2.0):
            assert host_stall_near(rep, at, at + 0.06), (rep["node"], at, rep["host_stalls_s"])
    # a trip or fail-safe only where a stall explains it
    assert excused_trips(p, c) == p["watchdog_trips"], p["watchdog_trips"]
    assert [t for t, s in p["state_changes"] if s == "FailSafe"] == [t["t"] for t in p["watchdog_trips"]]
    failsafe = [t for t, s in c["state_changes"] if s == "FailSafe"]
    assert excused_failsafes(p, c) == failsafe
    assert c["stale_sensor_events"] == len(failsafe)
