"""``hil demo`` over the default bus: plant and controller as two processes talking CAN.

Lockstep reproduces the in-process ``hil simulate``; real time tracks as well and loses no frame;
frames injected by a third process are counted under the right reason and do not disturb the loop;
two demos at once do not hear each other; what python-can's logger and ``--can-log`` capture
decodes with the DBC.
"""

from __future__ import annotations

import collections
import signal
import subprocess
import sys
import time

import can
import cantools
import numpy as np
import pytest
from helpers_hil import (
    DBC,
    RERUN_OFF,
    bus_args,
    bus_config,
    default_signals,
    demo_port,
    drain,
    env,
    excused_failsafes,
    excused_trips,
    fresh_port,
    kill_group,
    load_summaries,
    next_frame,
    open_bus,
    read_csv,
    rms_error,
    run_hil,
    start_hil,
)

from hil.bus.codec import Codec, crc8_profile2
from hil.bus.config import INTERFACE_LOCAL_GROUP
from hil.scenario import load_scenario

pytestmark = pytest.mark.bus

#: Codec reasons that mean a frame of the run itself was lost, altered or repeated.
LOSS_REASONS = ("counter_gap", "counter_repeat", "bad_crc")
#: Every rejection reason of the codec.
REJECT_REASONS = ("error_frame", "remote_frame", "extended_id", "fd_frame", "unknown_id", "bad_length", "bad_crc",
                  "counter_repeat", "counter_gap", "out_of_range", "decode_error", "foreign_sender")

REFERENCE_S = 20.0


# ---------------------------------------------------------------------------------------- 1


def test_lockstep_demo_reproduces_simulate(tmp_path):
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    demo = run_hil(["demo", "--lockstep", "--duration", 130, "--export", a, *RERUN_OFF], timeout=400)
    assert demo.returncode == 0, demo
    sim = run_hil(["simulate", "--duration", 130, "--export", b, *RERUN_OFF], timeout=200)
    assert sim.returncode == 0, sim
    ra, rb = read_csv(a), read_csv(b)
    assert len(ra["t"]) == len(rb["t"]) == 52000
    np.testing.assert_allclose(ra["t"], rb["t"], rtol=0, atol=1e-9)

    period = load_scenario("paper-constant").trajectory().period_s
    rms_demo, rms_sim = rms_error(ra, period, 2 * period), rms_error(rb, period, 2 * period)
    rel = abs(rms_demo - rms_sim) / rms_sim
    early = ra["t"] < 10.0
    dx = np.abs(ra["x"] - rb["x"])
    print(f"2nd-period RMS: demo (lockstep over CAN) {rms_demo * 1e3:.4f} mm, simulate {rms_sim * 1e3:.4f} mm, "
          f"relative difference {rel * 100:.4f} %; max |x_demo - x_sim| over the first 10 s "
          f"{dx[early].max() * 1e6:.3f} um, over the run {dx.max() * 1e6:.1f} um; demo wall time {demo.wall_s:.1f} s")
    # The only difference is the DBC's quantization of the sensors (2 um, 16 um/s, 0.25 mm/s^2): 0.81 um
    # over the first 10 s; at a velocity reversal, where d(u) jumps, it can move the dead-zone's
    # switch by a step, and x then differs by up to 0.16 mm for a moment; the RMS by 0.011 %.
    assert rel < 0.05e-2
    assert dx[early].max() < 1.5e-6
    assert dx.max() < 0.25e-3


def test_lockstep_demo_is_deterministic(tmp_path):
    paths = [tmp_path / "run1.csv", tmp_path / "run2.csv"]
    for path in paths:
        run = run_hil(["demo", "--lockstep", "--duration", 10, "--export", path, *RERUN_OFF], timeout=120)
        assert run.returncode == 0, run
    one, two = (p.read_bytes() for p in paths)
    assert one.count(b"\n") == 4001
    assert one == two


# ---------------------------------------------------------------------------------------- 2


def test_realtime_demo_tracks_like_lockstep_and_loses_no_frame(tmp_path, lockstep_reference):
    # Real time tracks within 0.1 % of lockstep in calm runs (1.000, 1.001); a host stall holds the
    # command through its skipped steps, which can cost a few tenths of a percent more. Once, no retry.
    ratio, plant = _realtime_run(tmp_path / "1", lockstep_reference)
    assert abs(ratio - 1) <= 0.02
    # and as lockstep with the run's own median latency as its transport delay
    p50_ms = plant["latency_s"]["p50"] * 1e3
    run = run_hil(["demo", "--lockstep", "--latency", p50_ms, "--duration", REFERENCE_S, "--export",
                   tmp_path / "delayed.csv", *RERUN_OFF], timeout=180)
    assert run.returncode == 0, run
    rms_rt = rms_error(read_csv(tmp_path / "1" / "rt.csv"), 5.0, REFERENCE_S)
    rms_delayed = rms_error(read_csv(tmp_path / "delayed.csv"), 5.0, REFERENCE_S)
    print(f"lockstep at the run's median latency {p50_ms:.3f} ms: RMS 5..20 s {rms_delayed * 1e3:.4f} mm, "
          f"real time {rms_rt * 1e3:.4f} mm")
    assert rms_rt == pytest.approx(rms_delayed, rel=0.05)


def _realtime_run(tmp_path, lockstep_reference):
    tmp_path.mkdir(parents=True)
    run_dir, csv = tmp_path / "summaries", tmp_path / "rt.csv"
    run = run_hil(["demo", "--duration", REFERENCE_S, "--export", csv, "--summary-dir", run_dir, *RERUN_OFF],
                  timeout=180)
    assert run.returncode == 0, run
    rms_rt = rms_error(read_csv(csv), 5.0, REFERENCE_S)
    rms_ls = rms_error(lockstep_reference, 5.0, REFERENCE_S)
    summaries = load_summaries(run_dir)
    p, c = summaries["plant"], summaries["controller"]
    lat = p["latency_s"]
    print(f"RMS 5..20 s: real time {rms_rt * 1e3:.3f} mm, lockstep {rms_ls * 1e3:.3f} mm "
          f"(ratio {rms_rt / rms_ls:.3f}); deadline misses {p['deadline_misses']} of {p['control_periods']} "
          f"({p['deadline_misses_in_stalls']} in stalls); latency p50 {lat['p50'] * 1e6:.0f} us, "
          f"p99 {lat['p99'] * 1e6:.0f} us, max {lat['max'] * 1e3:.2f} ms; watchdog trips {len(p['watchdog_trips'])}, "
          f"controller stale periods {c['stale_periods']}, stale events {c['stale_sensor_events']}")
    for kind, rep in summaries.items():
        codec = rep["bus"]["codec"]
        assert {r: codec[r] for r in REJECT_REASONS if codec[r]} == {}, (kind, codec)
        assert rep["exit_status"] == 0
    # every frame one node sent was received by the other (up to the last ones, sent as the other stopped)
    sent_cmd, got_cmd = c["bus"]["sent"]["ValveCommand"], p["bus"]["received"]["ValveCommand"]
    sent_sens, got_sens = p["bus"]["sent"]["PlantSensors"], c["bus"]["received"]["PlantSensors"]
    print(f"ValveCommand sent {sent_cmd} received {got_cmd}; PlantSensors sent {sent_sens} received {got_sens}")
    assert 0 <= sent_cmd - got_cmd <= 2
    assert 0 <= sent_sens - got_sens <= 2
    return rms_rt / rms_ls, p


# ---------------------------------------------------------------------------------------- 4

VC, PS = Codec("Plant").frame_id("ValveCommand"), Codec("Plant").frame_id("PlantSensors")
UNKNOWN_IDS = (0x123, 0x555, 0x7FF)

#: How many frames of each kind are injected.
INJECT = {
    "short_valve_command": 4,  # DLC 5 on the ValveCommand ID: plant bad_length, controller foreign_sender
    "short_plant_sensors": 4,  # DLC 3 on the PlantSensors ID: controller bad_length, plant foreign_sender
    "unknown_id": 6,  # both nodes: unknown_id
    "valve_command_bad_crc": 4,  # plant bad_crc
    "plant_sensors_bad_crc": 4,  # controller bad_crc
    "valve_command_replayed": 4,  # a real command sent again at once: plant counter_repeat
    "valve_command_counter_jump": 4,  # a real command with its counter advanced by 8, CRC valid: counter_gap
    "plant_sensors_out_of_range": 3,  # next counter, CRC valid, Position 1.02 m > 1 m: controller out_of_range
}


class Injector:
    def __init__(self, bus: can.BusABC, capture: list) -> None:
        self.bus, self.capture = bus, capture
        self.db = cantools.database.load_file(str(DBC))
        self.controller_codec, self.plant_codec = Codec("Controller"), Codec("Plant")
        self.n_unknown = 0

    def send(self, frame_id: int, data) -> None:
        self.bus.send(can.Message(arbitration_id=frame_id, data=bytes(data), dlc=len(data), is_extended_id=False))

    def short_valve_command(self):
        self.send(VC, bytes(range(5)))

    def short_plant_sensors(self):
        self.send(PS, bytes(range(3)))

    def unknown_id(self):
        self.send(UNKNOWN_IDS[self.n_unknown % len(UNKNOWN_IDS)], bytes(8))
        self.n_unknown += 1

    def valve_command_bad_crc(self):
        msg = self.controller_codec.encode("ValveCommand", {"ValveVoltage": 1.0, "SensorCounter": 0})
        data = bytearray(msg.data)
        data[0] ^= 0xA5
        self.send(VC, data)

    def plant_sensors_bad_crc(self):
        msg = self.plant_codec.encode("PlantSensors", {"Position": 0.01, "Velocity": 0.0, "Acceleration": 0.0})
        data = bytearray(msg.data)
        data[0] ^= 0x5A
        self.send(PS, data)

    def valve_command_replayed(self):
        real = next_frame(self.bus, VC, self.capture)
        self.send(VC, real.data)

    def valve_command_counter_jump(self):
        real = next_frame(self.bus, VC, self.capture)
        data = bytearray(real.data)
        data[1] = (data[1] & 0xF0) | (((data[1] & 0x0F) + 8) & 0x0F)
        data[0] = crc8_profile2(data, self.plant_codec.data_id("ValveCommand"))
        self.send(VC, data)

    def plant_sensors_out_of_range(self):
        real = next_frame(self.bus, PS, self.capture)
        message = self.db.get_message_by_name("PlantSensors")
        raw = message.decode(real.data, scaling=False, decode_choices=False)
        raw.update(Position=510_000, E2E_Counter=(raw["E2E_Counter"] + 1) & 0x0F, E2E_CRC=0)
        data = bytearray(message.encode(raw, scaling=False, padding=False, strict=False))
        data[0] = crc8_profile2(data, self.controller_codec.data_id("PlantSensors"))
        self.send(PS, data)


def _receive_until(bus, capture, t_end):
    while (left := t_end - time.monotonic()) > 0:
        msg = bus.recv(min(left, 0.02))
        if msg is not None:
            capture.append(msg)


def test_injected_frames_are_counted_per_reason_and_do_not_disturb_the_loop(tmp_path, lockstep_reference):
    ratio, _ = _injection_run(tmp_path / "1", lockstep_reference)
    assert abs(ratio - 1) <= 0.02  # the injected frames are rejected: the loop tracks as without them


def _injection_run(tmp_path, lockstep_reference):
    tmp_path.mkdir(parents=True)
    duration = 12.0
    port = fresh_port()
    run_dir, csv = tmp_path / "summaries", tmp_path / "injected.csv"
    bus = open_bus(bus_config(port))
    capture: list[can.Message] = []
    # SCHED_FIFO nodes: what is measured is the effect of the injected frames, not of this process
    # (or others on the 2 cores) taking the CPU from a node for 10 ms
    with open(tmp_path / "demo.out", "w") as out, open(tmp_path / "demo.err", "w") as err:
        demo = start_hil(["demo", "--duration", duration, *bus_args(port), "--summary-dir", run_dir, "--export", csv,
                          "--realtime-priority", *RERUN_OFF], out, err)
    try:
        next_frame(bus, VC, capture, timeout=60)  # the loop runs
        t0 = time.monotonic()
        plan = [kind for kind, n in INJECT.items() for _ in range(n)]
        plan = [plan[i] for i in np.random.default_rng(7).permutation(len(plan))]
        injector = Injector(bus, capture)
        slot = 7.0 / len(plan)  # from 2 s to 9 s of the 12 s run
        for i, kind in enumerate(plan):
            _receive_until(bus, capture, t0 + 2.0 + i * slot)
            getattr(injector, kind)()
        while demo.poll() is None:
            _receive_until(bus, capture, time.monotonic() + 0.1)
            assert time.monotonic() - t0 < 120, "the demo did not finish"
        drain(bus, capture)
    finally:
        kill_group(demo)
        bus.shutdown()
    demo_out, demo_err = (tmp_path / "demo.out").read_text(), (tmp_path / "demo.err").read_text()
    assert demo.returncode == 0, demo_out + demo_err

    summaries = load_summaries(run_dir)
    p, c = summaries["plant"], summaries["controller"]
    pc, cc = p["bus"]["codec"], c["bus"]["codec"]
    # What each node's codec makes of the frames in the order this process received them.
    replay = {"plant": Codec("Plant"), "controller": Codec("Controller")}
    for msg in capture:
        for codec in replay.values():
            codec.decode(msg)
    expected = {kind: replay[kind].stats.as_dict() for kind in replay}
    for kind, codec in (("plant", pc), ("controller", cc)):
        print(f"{kind}: " + ", ".join(f"{r} {codec[r]} (capture replay {expected[kind][r]})"
                                      for r in REJECT_REASONS if codec[r] or expected[kind][r]))

    # reasons that do not depend on timing: exactly the numbers injected
    assert pc["bad_length"] == INJECT["short_valve_command"]
    assert cc["bad_length"] == INJECT["short_plant_sensors"]
    assert pc["unknown_id"] == cc["unknown_id"] == INJECT["unknown_id"]
    assert pc["bad_crc"] == INJECT["valve_command_bad_crc"]
    assert cc["bad_crc"] == INJECT["plant_sensors_bad_crc"]
    # Each injected sequence frame is rejected exactly once. A replay is a repeat and an
    # out-of-range frame with the next counter is out_of_range when it reaches the node before the
    # next real frame (it is sent within microseconds of the one it follows: this is the rule);
    # otherwise it counts as a gap or a repeat. (This process's capture is printed above for a
    # reader: its order of the frames can differ from the node's under load, so it is no reference.)
    n_seq = INJECT["valve_command_replayed"] + INJECT["valve_command_counter_jump"]
    assert pc["counter_repeat"] + pc["counter_gap"] == n_seq
    assert pc["counter_gap"] >= INJECT["valve_command_counter_jump"]
    assert pc["counter_repeat"] >= INJECT["valve_command_replayed"] - 1
    assert pc["out_of_range"] == 0
    assert cc["out_of_range"] + cc["counter_repeat"] + cc["counter_gap"] == INJECT["plant_sensors_out_of_range"]
    assert cc["out_of_range"] >= INJECT["plant_sensors_out_of_range"] - 1
    for codec in (pc, cc):
        assert codec["decode_error"] == codec["extended_id"] == codec["fd_frame"] == 0
    # own-ID frames: the node's own echoes (all but the last few), and the injected ones, which this
    # process sent: another sender of the node's IDs, rejected as such (a replay too: its echo came first)
    own_plant = INJECT["short_plant_sensors"] + INJECT["plant_sensors_bad_crc"] + INJECT["plant_sensors_out_of_range"]
    own_ctrl = (INJECT["short_valve_command"] + INJECT["valve_command_bad_crc"] + INJECT["valve_command_replayed"]
                + INJECT["valve_command_counter_jump"])
    assert pc["foreign_sender"] == own_plant and cc["foreign_sender"] == own_ctrl, (pc, cc)
    assert 0 <= p["bus"]["sent_total"] - pc["own_frame"] <= 3
    assert 0 <= c["bus"]["sent_total"] - cc["own_frame"] <= 3

    # the loop is undisturbed
    rms_inj = rms_error(read_csv(csv), 5.0, duration)
    rms_ref = rms_error(lockstep_reference, 5.0, duration)
    print(f"RMS 5..{duration:g} s: with injection {rms_inj * 1e3:.3f} mm, lockstep reference {rms_ref * 1e3:.3f} mm; "
          f"plant deadline misses {p['deadline_misses']}, controller stale periods {c['stale_periods']}")
    # No watchdog trip and no fail-safe, except where a node's summary shows a stall:
    # injected frames never cost a node its accepted frames.
    stalls = (p["host_stalls_s"], p["own_stalls_s"], c["host_stalls_s"], c["own_stalls_s"])
    assert excused_trips(p, c) == p["watchdog_trips"], (p["watchdog_trips"], stalls)
    failsafe_at = [t for t, s in c["state_changes"] if s == "FailSafe"]
    assert len(failsafe_at) == c["stale_sensor_events"]
    assert excused_failsafes(p, c) == failsafe_at, (failsafe_at, stalls)
    assert [t for t, s in p["state_changes"] if s == "FailSafe"] == [trip["t"] for trip in p["watchdog_trips"]]
    for rep in (p, c):
        assert rep["exit_status"] == 0
    return rms_inj / rms_ref, p


# ---------------------------------------------------------------------------------------- 5


def test_two_demos_at_once_do_not_hear_each_other(tmp_path):
    runs = []
    for i in range(2):
        d = tmp_path / f"run{i}"
        d.mkdir()
        # SCHED_FIFO nodes: four loops on two cores must not starve each other's socket buffers into
        # overflowing (the kernel drops frames then, counted as counter gaps), which is not crosstalk
        with open(d / "out", "w") as out, open(d / "err", "w") as err:
            runs.append((d, start_hil(["demo", "--duration", 8, "--summary-dir", d / "summaries", "--realtime-priority",
                                       *RERUN_OFF], out, err)))
    try:
        for _, proc in runs:
            proc.wait(120)
    finally:
        for _, proc in runs:
            kill_group(proc)
    ports = []
    for d, proc in runs:
        stdout = (d / "out").read_text()
        assert proc.returncode == 0, stdout + (d / "err").read_text()
        ports.append(demo_port(stdout))
        summaries = load_summaries(d / "summaries")
        p, c = summaries["plant"], summaries["controller"]
        for kind, rep in summaries.items():
            codec = rep["bus"]["codec"]
            assert codec["unknown_id"] == 0, (kind, codec)
            assert {r: codec[r] for r in LOSS_REASONS if codec[r]} == {}, (kind, codec)
        # each node heard what the other node of its own run sent, no more
        for sender, receiver in ((c, p), (p, c)):
            for name, n_sent in sender["bus"]["sent"].items():
                n_got = receiver["bus"]["received"].get(name, 0)
                assert 0 <= n_sent - n_got <= 2, (name, n_sent, n_got)
        print(f"run on port {ports[-1]}: plant sent {p['bus']['sent_total']} received {p['bus']['received_total']}, "
              f"controller sent {c['bus']['sent_total']} received {c['bus']['received_total']}, "
              f"plant deadline misses {p['deadline_misses']}, watchdog trips {len(p['watchdog_trips'])}")
    assert ports[0] != ports[1]


# ---------------------------------------------------------------------------------------- 6


def _decode_log(path, db):
    """Frames of a log file, counted per DBC message; every one must decode."""
    counts = collections.Counter()
    ids = {m.frame_id for m in db.messages}
    codecs = (Codec("Plant"), Codec("Controller"))
    with can.LogReader(str(path)) as reader:
        for msg in reader:
            assert msg.arbitration_id in ids, f"0x{msg.arbitration_id:x} is not a DBC ID"
            name = db.get_message_by_frame_id(msg.arbitration_id).name
            db.decode_message(msg.arbitration_id, msg.data)
            for codec in codecs:
                codec.decode(msg)
            counts[name] += 1
    for codec in codecs:  # in log order the E2E checks pass too
        stats = codec.stats.as_dict()
        assert {r: stats[r] for r in REJECT_REASONS if stats[r]} == {}, stats
    return counts


def _check_counts(counts, summaries, label):
    sent = {**summaries["plant"]["bus"]["sent"], **summaries["controller"]["bus"]["sent"]}
    print(f"{label}: " + ", ".join(f"{name} {counts[name]}/{n}" for name, n in sorted(sent.items())))
    assert set(counts) <= set(sent)
    for name, n in sent.items():
        assert counts[name] == n, (label, name, counts[name], n)


def test_can_logger_and_can_log_capture_decode_with_the_dbc(tmp_path):
    db = cantools.database.load_file(str(DBC))
    port = fresh_port()
    capture = tmp_path / "capture.log"
    with open(tmp_path / "logger.out", "w") as log_out:
        logger = subprocess.Popen(
            [sys.executable, "-m", "can.logger", "-i", "udp_multicast", "-c", INTERFACE_LOCAL_GROUP,
             "--bus-kwargs", f"port={port}", "fd=False", "-f", str(capture)],
            stdout=log_out, stderr=subprocess.STDOUT, env=env(), start_new_session=True, preexec_fn=default_signals)
    try:
        deadline = time.monotonic() + 60
        while "Connected to" not in (tmp_path / "logger.out").read_text():
            assert logger.poll() is None and time.monotonic() < deadline, (tmp_path / "logger.out").read_text()
            time.sleep(0.05)
        run = run_hil(["demo", "--duration", 5, *bus_args(port), "--can-log", tmp_path / "run.blf",
                       "--summary-dir", tmp_path / "summaries", *RERUN_OFF], timeout=120)
        assert run.returncode == 0, run
        logger.send_signal(signal.SIGINT)
        logger.wait(30)
    finally:
        kill_group(logger)
    summaries = load_summaries(tmp_path / "summaries")
    _check_counts(_decode_log(capture, db), summaries, "python -m can.logger (.log)")
    _check_counts(_decode_log(tmp_path / "run.blf", db), summaries, "hil demo --can-log run.blf")

    run = run_hil(["demo", "--duration", 3, "--can-log", tmp_path / "run.asc", "--summary-dir", tmp_path / "reports2",
                   *RERUN_OFF], timeout=120)
    assert run.returncode == 0, run
    _check_counts(_decode_log(tmp_path / "run.asc", db), load_summaries(tmp_path / "reports2"),
                  "hil demo --can-log run.asc")
