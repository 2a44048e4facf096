"""``--rerun-ab``: telemetry on and off in alternate windows of one run, and the loop figures of each."""

from __future__ import annotations

import json
import os

os.environ["CI"] = "1"  # Rerun analytics off, in this process and in every child

import numpy as np
import pytest
from helpers_hil import bus_args, fresh_port, run_hil

from hil.errors import HilError
from hil.telemetry import TelemetrySession, open_telemetry, read_recording
from hil.telemetry.ab import ABCounter, ABWindows, neighbour_ratios
from hil.telemetry.flusher import _Stream
from hil.telemetry.telemetry import Telemetry

S = 1_000_000_000  # ns


def test_windows_alternate_and_leave_out_each_start():
    w = ABWindows.for_flush_period(3.0, 0.5)
    assert w.settle_s == 0.75
    assert [w.logging(t) for t in (0, 3 * S - 1, 3 * S, 6 * S - 1, 6 * S)] == [True, True, False, False, True]
    assert w.phase(0) is None and w.phase(750_000_000 - 1) is None
    assert w.phase(750_000_000) is True and w.phase(3 * S - 1) is True
    assert w.phase(3 * S + 700_000_000) is None and w.phase(3 * S + 750_000_000) is False
    with pytest.raises(HilError, match="too short; at least 1.5 s"):
        ABWindows.for_flush_period(1.0, 0.5)


def test_neighbour_ratios_set_each_off_window_against_the_on_windows_around_it():
    # window 1 (off) between 12 and 14, window 3 between 14 and 16; window 5 has no steps
    assert neighbour_ratios([[0, 5, 12.0], [1, 5, 10.0], [2, 5, 14.0], [3, 5, 8.0], [4, 5, 16.0],
                             [5, 0, 0.0]]) == pytest.approx([0.3, 0.875])
    assert neighbour_ratios([[1, 3, 1.0]]) == []


def test_counter_keeps_on_and_off_apart():
    c = ABCounter(ABWindows(2.0, 0.5))
    h = 1.25e-3
    for step in range(int(8.0 / h)):  # 8 s: two on and two off windows
        t = step * h
        on = int(t // 2.0) % 2 == 0
        c.worked(t, 20e-6 if on else 10e-6)
        if step % 2 == 0:
            c.period(t)
            if step % 200 == 0:
                c.missed(t, "stall" if step % 400 == 0 else "late")
    s = c.summary()
    assert s["period_s"] == 2.0 and s["settle_s"] == 0.5
    for side, work in (("on", 20e-6), ("off", 10e-6)):
        assert s[side]["steps"] == 2 * 1.5 / h  # 1.5 s counted of each 2 s window
        assert s[side]["control_periods"] == 2 * 1.5 / h / 2
        assert s[side]["work_s"]["p50"] == pytest.approx(work, rel=0.01)
        assert s[side]["work_s"]["max"] == work
    assert [k for k, _, _ in s["windows"]] == [0, 1, 2, 3]
    assert [n for _, n, _ in s["windows"]] == [1.5 / h] * 4
    assert [m for _, _, m in s["windows"]] == pytest.approx([20e-6, 10e-6, 20e-6, 10e-6])
    assert neighbour_ratios(s["windows"]) == pytest.approx([1.0, 1.0])  # on is twice off
    # misses every 0.25 s; per counted 1.5 s: 6 of them, half in stalls
    assert s["on"]["deadline_misses"] == s["off"]["deadline_misses"] == 12
    assert s["on"]["deadline_misses_in_stalls"] == s["off"]["deadline_misses_in_stalls"] == 6
    assert s["on"]["deadline_misses_by_kind"] == s["off"]["deadline_misses_by_kind"] == {"stall": 6, "late": 6}


def test_groups_log_only_in_on_windows(tmp_path):
    path = tmp_path / "ab.rrd"
    tel = open_telemetry("plant", [f"save={path}"], notify=lambda m: None, ab_period_s=2.0)
    assert tel.ab is not None and tel.ab.period_s == 2.0
    g = tel.group("plant", ["position/x"])
    w = tel.group("controller", ["command/u"], wall_clock=True)
    times = np.arange(0, 8 * S, 10_000_000)
    for t in times.tolist():
        g.append(t, (t * 1e-9,))
        w.append(t, (-t * 1e-9,))
    tel.state("plant", 3 * S, "Running")  # states are logged in every window
    tel.close()
    on = times[(times // (2 * S)) % 2 == 0]
    assert tel.stats()["rows_appended"] == 2 * len(on) == len(times)
    rec = read_recording(path)
    t, v = rec["/plant/position/x"]
    assert t.tolist() == on.tolist() and np.allclose(v, on * 1e-9)
    t, v = rec["/controller/command/u"]
    assert t.tolist() == on.tolist() and np.allclose(v, -on * 1e-9)
    assert rec.texts["/plant/state"] == [(3 * S, "Running")]


class _CountingRecording:
    """Stands in for a RecordingStream: counts flushes, accepts everything else."""

    def __init__(self) -> None:
        self.flushes = 0

    def flush(self, timeout_sec=None) -> None:
        self.flushes += 1

    def __getattr__(self, name):
        return lambda *a, **k: None


def test_flusher_makes_no_rerun_call_when_there_is_nothing_new():
    rec = _CountingRecording()
    tel = Telemetry("plant", [_Stream("fake", "file", rec)], recording_id="r", period=3600)
    g = tel.group("plant", ["position/x"])
    for _ in range(3):
        tel._cycle(1.0)
    assert rec.flushes == 0, "an idle cycle (an off window) calls nothing in Rerun"
    g.append(0, (1.0,))
    tel._cycle(1.0)
    assert rec.flushes == 1
    tel._cycle(1.0)
    assert rec.flushes == 1
    tel.close()
    assert rec.flushes == 2, "the final flush always runs"


def test_session_passes_ab_to_children_and_checks_it_first(tmp_path):
    with TelemetrySession.for_parent([f"save={tmp_path / 'x.rrd'}"], ab_period_s=2.5) as s:
        args = s.child_args()
        assert args[args.index("--rerun-ab") + 1] == "2.5"
    with pytest.raises(HilError, match="needs a sink, not --rerun off"):
        TelemetrySession.for_parent(["off"], ab_period_s=3.0)
    with pytest.raises(HilError, match="too short"):
        TelemetrySession.for_parent([f"save={tmp_path / 'y.rrd'}"], ab_period_s=1.0)
    with pytest.raises(HilError, match="needs a sink"):
        open_telemetry("plant", ["off"], ab_period_s=3.0)


@pytest.mark.parametrize("extra, message", [
    (["--rerun", "off", "--rerun-ab", "3"], "needs a sink, not --rerun off"),
    (["--rerun", "save=SAVE", "--rerun-ab", "1"], "too short; at least 1.5 s"),
    (["--rerun", "save=SAVE", "--rerun-ab", "3", "--lockstep"], "cannot be used with --lockstep"),
])
def test_demo_refuses_ab_it_cannot_measure(tmp_path, extra, message):
    extra = [a.replace("SAVE", str(tmp_path / "r.rrd")) for a in extra]
    run = run_hil(["demo", "--duration", 2, *bus_args(fresh_port()), *extra], timeout=60)
    assert run.returncode == 1, run
    assert run.stderr.startswith("error: ") and message in run.stderr and "Traceback" not in run.stderr
    assert not (tmp_path / "r.rrd").exists()


def test_simulate_has_no_ab_option(tmp_path):
    run = run_hil(["simulate", "--rerun", f"save={tmp_path / 's.rrd'}", "--rerun-ab", "3"], timeout=60)
    assert run.returncode == 2 and "unrecognized arguments: --rerun-ab" in run.stderr


@pytest.mark.bus
def test_demo_splits_a_real_time_run(tmp_path):
    """A 6 s run in 1.5 s windows: both nodes report work for both kinds; the file holds on windows only."""
    out = tmp_path / "ab.rrd"
    run = run_hil(["demo", "--duration", 6, *bus_args(fresh_port()), "--rerun", f"save={out}",
                   "--rerun-ab", "1.5", "--report-dir", tmp_path / "reports"], timeout=120)
    assert run.returncode == 0, run
    assert "telemetry on against off, in alternate windows of 1.5 s" in run.stdout
    assert "plant work per step: p50" in run.stdout and "controller work per step: p50" in run.stdout
    plant = json.loads((tmp_path / "reports" / "plant.json").read_text())
    controller = json.loads((tmp_path / "reports" / "controller.json").read_text())
    for rep, per_window in ((plant, 600), (controller, 300)):  # 0.75 s counted of each window, two each
        ab = rep["telemetry_ab"]
        assert ab["period_s"] == 1.5 and ab["settle_s"] == 0.75
        for side in ("on", "off"):
            # every step that ran counts; a host stall's skipped steps have no work of their own. A
            # sample-triggered period whose frame came after its fallback ran runs twice (held, then
            # with the frame): up to 2 % more
            assert 0.5 * 2 * per_window <= ab[side]["steps"] <= 1.02 * 2 * per_window, (side, ab)
            assert ab[side]["work_s"]["p50"] > 0
    p = plant["telemetry_ab"]
    assert [w[0] for w in p["windows"]] == [0, 1, 2, 3]
    assert p["on"]["control_periods"] == p["off"]["control_periods"] == 600
    assert p["on"]["deadline_misses"] + p["off"]["deadline_misses"] <= plant["deadline_misses"]
    for rep, node in ((plant, "plant"), (controller, "controller")):
        threads = rep["threads_cpu_s"]  # CPU by thread: the loop did the work, the flusher little
        assert threads["loop"] > 0.5 and threads[f"hil-telemetry-{node}"] < threads["loop"] / 5, threads
    rec = read_recording(out)
    for ent in ("/plant/position/x", "/controller/command/u"):
        t, _ = rec[ent]
        assert len(t) > 0
        assert ((t // 1_500_000_000) % 2 == 0).all(), f"{ent} logged in an off window"
        assert t.max() >= 3_000_000_000, "the second on window is there too"
    assert [s for _, s in rec.texts["/plant/state"]][-1] == "Stopped"
