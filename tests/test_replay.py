"""`hil replay`: a lockstep trace replayed with the same scenario and law matches exactly; a
firmware change is caught; `--to-bus` plays the plant's frames at their recorded spacing."""

from __future__ import annotations

import json
import subprocess
import sys
import threading

import can
import pytest
from helpers_hil import RERUN_OFF, fresh_port, run_hil

from hil.bus.codec import load_database
from hil.bus.config import INTERFACE_LOCAL_GROUP
from hil.replay import read_trace

pytestmark = pytest.mark.bus


@pytest.fixture(scope="module")
def trace(tmp_path_factory):
    path = tmp_path_factory.mktemp("trace") / "run.blf"
    r = run_hil(["demo", "--lockstep", "--duration", 10, "--can-log", path, *RERUN_OFF], timeout=120)
    assert r.returncode == 0, r
    return path


def hil(*args):
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True, timeout=300)


def test_a_lockstep_trace_replays_exactly(trace, tmp_path):
    r = hil("replay", str(trace), "--json", str(tmp_path / "r.json"))
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads((tmp_path / "r.json").read_text())
    assert doc["matches"] and doc["timing"] == "lockstep" and doc["max_difference_v"] == 0.0
    assert doc["samples"] == doc["commands"] == doc["compared"] == 4000


@pytest.mark.parametrize("change", [["--law", "nocomp"], ["--scenario", "KAPPA"]])
def test_a_firmware_change_is_caught(trace, tmp_path, change):
    if change[-1] == "KAPPA":  # the same firmware with another gain
        other = tmp_path / "k.toml"
        other.write_text('base = "paper-constant"\n[controller]\nkappa = 1.01\n')
        change = ["--scenario", str(other)]
    r = hil("replay", str(trace), *change, "--json", str(tmp_path / "r.json"))
    assert r.returncode == 3, r.stdout + r.stderr
    doc = json.loads((tmp_path / "r.json").read_text())
    d = doc["first_divergence"]
    assert not doc["matches"] and d["recorded_v"] != d["replayed_v"] and doc["max_difference_v"] > 0
    assert "first divergence: command" in r.stdout


def test_bad_traces_are_errors(tmp_path):
    r = hil("replay", str(tmp_path / "none.blf"))
    assert r.returncode == 1 and "no such trace file" in r.stderr
    odd = tmp_path / "t.xyz"
    odd.write_text("nothing")
    r = hil("replay", str(odd))
    assert r.returncode == 1 and r.stderr.startswith("error: ") and "Traceback" not in r.stderr


def test_to_bus_plays_the_plants_frames_in_order(trace):
    port = fresh_port()
    db = load_database()
    plant_ids = {db.get_message_by_name(n).frame_id for n in ("PlantSensors", "PlantStatus", "PlantHeartbeat")}
    recorded = [m for m in read_trace(trace) if m.arbitration_id in plant_ids]
    got = []
    rx = can.Bus(interface="udp_multicast", channel=INTERFACE_LOCAL_GROUP, port=port, receive_own_messages=False)
    done = threading.Event()

    def listen():
        while not done.is_set():
            m = rx.recv(0.2)
            if m is not None:
                got.append(m)

    t = threading.Thread(target=listen)
    t.start()
    try:
        r = hil("replay", str(trace), "--to-bus", "--bus", f"udp_multicast:{INTERFACE_LOCAL_GROUP}",
                "--bus-option", f"port={port}")
        assert r.returncode == 0, r.stderr
        assert f"played {len(recorded)} frames" in r.stdout
    finally:
        done.set()
        t.join()
        rx.shutdown()
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in recorded]
    # never faster than recorded: the span on the bus is at least the trace's
    assert got[-1].timestamp - got[0].timestamp >= 0.99 * (recorded[-1].timestamp - recorded[0].timestamp)
