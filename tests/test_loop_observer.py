"""The loop observer hook (hil.nodes.observer), and the measurement tool that uses it to run
telemetry on and off in alternate windows of one run (tests/benchmarks/ab_windows.py)."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ["CI"] = "1"  # Rerun analytics off, in this process and in every child

import numpy as np
import pytest
from helpers_hil import bus_args, fresh_port, run_hil

from hil.errors import HilError
from hil.telemetry import open_telemetry, read_recording
from hil.telemetry.flusher import _Stream
from hil.telemetry.telemetry import Telemetry

BENCH = Path(__file__).resolve().parent / "benchmarks"
sys.path.insert(0, str(BENCH))
from ab_windows import ABCounter, ABWindows, neighbour_ratios  # noqa: E402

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
    tel = open_telemetry("plant", [f"save={path}"], notify=lambda m: None)
    g = tel.group("plant", ["position/x"])
    w = tel.group("controller", ["command/u"], wall_clock=True)
    windows = ABWindows.for_flush_period(2.0, tel.period)
    assert tel.groups == (g, w)
    for grp in tel.groups:
        grp.keep_only(windows.logging)
    times = np.arange(0, 8 * S, 10_000_000)
    for t in times.tolist():
        g.append(t, (t * 1e-9,))
        w.append(t, (-t * 1e-9,))
    tel.state("plant", 3 * S, "Running")  # states are logged in every window
    tel.close()
    on = times[(times // (2 * S)) % 2 == 0]
    assert tel.stats()["rows_appended"] == 2 * len(on)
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


def _observe(monkeypatch, factory: str, period_s: float | None = None) -> None:
    """Every node started from here on loads ``factory`` as its loop observer."""
    monkeypatch.setenv("HIL_LOOP_OBSERVER", factory)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(BENCH), os.environ.get("PYTHONPATH", "")]))
    if period_s is not None:
        monkeypatch.setenv("HIL_AB_PERIOD_S", str(period_s))


@pytest.mark.parametrize("factory, message", [
    ("no_such_module:observer", "HIL_LOOP_OBSERVER=no_such_module:observer: No module named 'no_such_module'"),
    ("ab_windows:nothing", "HIL_LOOP_OBSERVER=ab_windows:nothing: module 'ab_windows' has no attribute 'nothing'"),
    ("builtins:slice", "HIL_LOOP_OBSERVER=builtins:slice: the factory returned slice, not a LoopObserver"),
])
def test_a_bad_observer_is_a_clear_error(monkeypatch, factory, message):
    _observe(monkeypatch, factory)
    run = run_hil(["plant", "--lockstep", "--duration", 1, *bus_args(fresh_port()), "--rerun", "off"], timeout=60)
    assert run.returncode == 1, run
    assert f"error: {message}" in run.stderr and "Traceback" not in run.stderr, run.stderr


@pytest.mark.parametrize("extra, message", [
    (["--rerun", "off"], "compares the loop with and without telemetry: it needs a sink, not --rerun off"),
    (["--rerun", "save=SAVE", "--lockstep"], "measures the real-time loop; a lockstep run has no deadlines to compare"),
])
def test_ab_windows_refuse_what_they_cannot_measure(tmp_path, monkeypatch, extra, message):
    _observe(monkeypatch, "ab_windows:observer", 3.0)
    extra = [a.replace("SAVE", str(tmp_path / "r.rrd")) for a in extra]
    run = run_hil(["plant", "--duration", 2, *bus_args(fresh_port()), *extra], timeout=60)
    assert run.returncode == 1, run
    assert f"error: HIL_AB_PERIOD_S {message}" in run.stderr and "Traceback" not in run.stderr, run.stderr


@pytest.mark.bus
def test_demo_splits_a_real_time_run(tmp_path, monkeypatch):
    """A 6 s run in 1.5 s windows: both nodes report work for both kinds; the file holds on windows only."""
    _observe(monkeypatch, "ab_windows:observer", 1.5)
    out = tmp_path / "ab.rrd"
    run = run_hil(["demo", "--duration", 6, *bus_args(fresh_port()), "--rerun", f"save={out}",
                   "--summary-dir", tmp_path / "summaries"], timeout=120)
    assert run.returncode == 0, run
    plant = json.loads((tmp_path / "summaries" / "plant.json").read_text())
    controller = json.loads((tmp_path / "summaries" / "controller.json").read_text())
    for rep, per_window in ((plant, 600), (controller, 300)):  # 0.75 s counted of each window, two each
        ab = rep["observer"]["telemetry_ab"]
        assert ab["period_s"] == 1.5 and ab["settle_s"] == 0.75
        for side in ("on", "off"):
            # every step that ran counts; a host stall's skipped steps have no work of their own. A
            # sample-triggered period whose frame came after its fallback ran runs twice (held, then
            # with the frame): up to 2 % more
            assert 0.5 * 2 * per_window <= ab[side]["steps"] <= 1.02 * 2 * per_window, (side, ab)
            assert ab[side]["work_s"]["p50"] > 0
    p = plant["observer"]["telemetry_ab"]
    assert [w[0] for w in p["windows"]] == [0, 1, 2, 3]
    assert p["on"]["control_periods"] == p["off"]["control_periods"] == 600
    assert p["on"]["deadline_misses"] + p["off"]["deadline_misses"] <= plant["deadline_misses"]
    for rep, node in ((plant, "plant"), (controller, "controller")):
        threads = rep["observer"]["threads_cpu_s"]  # CPU by thread: the loop did the work, the flusher little
        assert threads["loop"] > 0.5 and threads[f"hil-telemetry-{node}"] < threads["loop"] / 5, threads
    rec = read_recording(out)
    for ent in ("/plant/position/x", "/controller/command/u"):
        t, _ = rec[ent]
        assert len(t) > 0
        assert ((t // 1_500_000_000) % 2 == 0).all(), f"{ent} logged in an off window"
        assert t.max() >= 3_000_000_000, "the second on window is there too"
    assert [s for _, s in rec.texts["/plant/state"]][-1] == "Stopped"


@pytest.mark.bus
def test_no_observer_leaves_the_summary_as_it_is(tmp_path):
    run = run_hil(["demo", "--lockstep", "--duration", 1, *bus_args(fresh_port()), "--rerun", "off",
                   "--summary-dir", tmp_path], timeout=60)
    assert run.returncode == 0, run
    for node in ("plant", "controller"):
        assert "observer" not in json.loads((tmp_path / f"{node}.json").read_text())
