"""``hil demo`` and the nodes from a user's seat: Ctrl-C, a killed parent, clear failures."""

from __future__ import annotations

import json
import os
import signal
import time

import pytest
from helpers_hil import (
    RERUN_OFF,
    bus_args,
    bus_config,
    child_pids,
    fresh_port,
    kill_group,
    next_frame,
    open_bus,
    pid_alive,
    run_hil,
    start_hil,
)

from hil.bus.codec import Codec

pytestmark = pytest.mark.bus

VC, PS = Codec("Plant").frame_id("ValveCommand"), Codec("Plant").frame_id("PlantSensors")


def _start_running_demo(tmp_path, extra=(), sigint_ignored=False):
    """A 60 s real-time demo, in its own session; returns (process, {pid: args} of its nodes) once
    both nodes are running (their frames are on the bus)."""
    port = fresh_port()
    bus = open_bus(bus_config(port))
    with open(tmp_path / "demo.out", "w") as out, open(tmp_path / "demo.err", "w") as err:
        demo = start_hil(["demo", "--duration", 60, *bus_args(port), *RERUN_OFF, *extra], out, err,
                         sigint_ignored=sigint_ignored)
    try:
        seen: list = []
        next_frame(bus, PS, seen, timeout=60)
        next_frame(bus, VC, seen, timeout=10)
        nodes = {pid: args for pid, args in child_pids(demo.pid).items()
                 if " hil plant " in args or " hil controller " in args}
        assert len(nodes) == 2, nodes
    except BaseException:
        kill_group(demo)
        raise
    finally:
        bus.shutdown()
    return demo, nodes


def _wait_gone(pids, timeout):
    deadline = time.monotonic() + timeout
    while any(pid_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.02)
    return [p for p in pids if pid_alive(p)]


@pytest.mark.parametrize("inherited", ["default", "ignored"])
def test_ctrl_c_stops_demo_and_both_nodes(tmp_path, inherited):
    """Also when the demo was started with SIGINT ignored, as a background job of a script is: the
    parent and its nodes treat SIGINT alike, and the user sees one clear last line."""
    demo, nodes = _start_running_demo(tmp_path, sigint_ignored=inherited == "ignored")
    try:
        t0 = time.monotonic()
        os.killpg(demo.pid, signal.SIGINT)  # as the terminal does: the whole foreground group
        status = demo.wait(15)  # a hang guard; the time taken is printed
        took = time.monotonic() - t0
        left = _wait_gone(nodes, 10)
    finally:
        kill_group(demo)
    stdout, stderr = (tmp_path / "demo.out").read_text(), (tmp_path / "demo.err").read_text()
    print(f"demo exited with {status} {took:.2f} s after SIGINT; stderr:\n{stderr}")
    assert status in (130, 1), stdout + stderr
    assert "interrupted" in stderr.splitlines()[-1]
    assert "Traceback" not in stderr and "Exception ignored" not in stderr, stderr
    assert "error: StopRequested" not in stderr
    assert left == [], {p: nodes[p] for p in left}


def test_killed_demo_parent_leaves_no_orphan(tmp_path):
    demo, nodes = _start_running_demo(tmp_path)
    try:
        t0 = time.monotonic()
        os.kill(demo.pid, signal.SIGKILL)
        demo.wait(10)
        left = _wait_gone(nodes, 10)
        took = time.monotonic() - t0
    finally:
        for pid in nodes:
            if pid_alive(pid):
                os.kill(pid, signal.SIGKILL)
        kill_group(demo)
    print(f"nodes gone {took:.2f} s after the parent was killed; stderr:\n{(tmp_path / 'demo.err').read_text()}")
    assert left == [], {p: nodes[p] for p in left}


def test_lockstep_plant_alone_fails_clearly():
    run = run_hil(["plant", "--lockstep", "--reply-timeout", 0.4, "--duration", 1, *bus_args(fresh_port()),
                   *RERUN_OFF], timeout=60)
    print(run)
    assert run.returncode == 1
    assert run.stderr.startswith("error: ")
    assert "no controller heartbeat" in run.stderr and "not answering" in run.stderr
    assert "Traceback" not in run.stderr


@pytest.mark.parametrize("trigger", ["sample", "timer"])
def test_real_time_controller_without_a_plant_fails_clearly_and_reports(trigger, tmp_path):
    """Real hardware that never answers: the firmware waits five reply timeouts for a first sample."""
    summary = tmp_path / "c.json"
    run = run_hil(["controller", "--trigger", trigger, "--reply-timeout", 0.2, "--duration", 1, "--summary", summary,
                   *bus_args(fresh_port()), *RERUN_OFF], timeout=60)
    assert run.returncode == 1, run
    assert run.stderr.startswith("error: controller: no sensor frame within 1 s"), run
    assert "Traceback" not in run.stderr
    rep = json.loads(summary.read_text())
    assert rep["state"] == "Stopped" and rep["steps"] == 0 and rep["exit_status"] == 1


@pytest.mark.parametrize("first", ["plant", "controller"])
def test_lockstep_nodes_started_by_hand_in_either_order(first, tmp_path):
    """Without hil demo's start signal: the plant sends its first sample only once it hears the
    controller's heartbeat, so the node started second, a second later, finds the run waiting."""
    port = fresh_port()
    second = "controller" if first == "plant" else "plant"
    procs = {}
    try:
        for kind in (first, second):
            out = open(tmp_path / f"{kind}.err", "w")  # noqa: SIM115 - closed with the process
            procs[kind] = (start_hil([kind, "--lockstep", "--duration", 0.5, *bus_args(port), *RERUN_OFF,
                                      "--summary", tmp_path / f"{kind}.json"], out, out), out)
            if kind == first:
                time.sleep(1.0)
        for kind, (proc, out) in procs.items():
            assert proc.wait(60) == 0, (tmp_path / f"{kind}.err").read_text()
            out.close()
    finally:
        for proc, _ in procs.values():
            kill_group(proc)
    plant = json.loads((tmp_path / "plant.json").read_text())
    controller = json.loads((tmp_path / "controller.json").read_text())
    assert plant["steps"] == 400 and controller["steps"] == 200
    assert plant["bus"]["received"]["ValveCommand"] == 200
    assert plant["bus"]["rejected_total"] == 0 and controller["bus"]["rejected_total"] == 0


@pytest.mark.parametrize("spec, expected", [
    ("virtual", "does not cross processes"),
    ("udp_multicast:ff15::1", "would reach the network"),
    ("nosuchiface", "valid interfaces: "),
])
def test_demo_refuses_bad_buses(spec, expected):
    run = run_hil(["demo", "--bus", spec, "--duration", 1, *RERUN_OFF], timeout=60)
    print(run)
    assert run.returncode == 1
    assert run.stderr.startswith("error: ") and expected in run.stderr
    assert "Traceback" not in run.stderr
    if spec == "nosuchiface":
        assert "udp_multicast" in run.stderr and "socketcan" in run.stderr and "virtual" in run.stderr
    if spec.startswith("udp_multicast"):
        assert "--allow-network" in run.stderr


def test_a_cpu_the_node_may_not_use_is_a_clear_error():
    run = run_hil(["plant", "--duration", 1, "--cpu", 4096, *RERUN_OFF], timeout=60)
    assert run.returncode == 1, run
    assert run.stderr.startswith("error: --cpu 4096: cannot run the loop there") and "Traceback" not in run.stderr


def test_latency_model_outside_lockstep_is_refused():
    for cmd in (["plant"], ["demo"]):
        run = run_hil([*cmd, "--duration", 1, "--latency", 2, *RERUN_OFF], timeout=60)
        assert run.returncode == 1, run
        assert "error: --latency models the delay in lockstep" in run.stderr, run
