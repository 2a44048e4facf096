"""Pacer and TimingStats, driven by a fake clock: behaviour only, never wall-clock bounds."""

from __future__ import annotations

import itertools
import math
import random

import pytest

from hil.timing import Pacer, TimingStats, reset_normal_priority, try_realtime_priority


class FakeClock:
    """A clock that advances by ``step`` on each read and by the requested time on sleep."""

    def __init__(self, t0: float = 100.0, step: float = 1e-6) -> None:
        self.t = t0
        self.step = step
        self.sleeps: list[float] = []
        self.reads = 0

    def __call__(self) -> float:
        self.reads += 1
        self.t += self.step
        return self.t

    def sleep(self, seconds: float) -> None:
        assert seconds >= 0
        self.sleeps.append(seconds)
        self.t += seconds

    def stall(self, seconds: float) -> None:
        self.t += seconds


def make(period=0.0025, spin=3e-4, step=1e-6, start=None):
    clk = FakeClock(step=step)
    pacer = Pacer(period, spin_s=spin, clock=clk, sleep=clk.sleep, start=start)
    return clk, pacer


def test_regular_ticks_on_grid_no_skips():
    clk, p = make()
    t0 = p.start
    for k in range(1, 201):
        assert p.wait() == 0
        assert p.tick == k
        # woke at or just after the deadline, never before
        assert clk.t >= t0 + k * p.period_s
        assert clk.t - (t0 + k * p.period_s) < 1e-5
    assert p.missed == 0
    assert p.stats.count == 200


def test_sleeps_until_spin_window_then_spins():
    clk, p = make(period=0.0025, spin=3e-4)
    p.wait()
    # one sleep of about period - spin, then spinning on the clock
    assert len(clk.sleeps) == 1
    assert clk.sleeps[0] == pytest.approx(0.0025 - 3e-4, abs=1e-5)
    assert clk.reads > 100  # spun for ~300 µs at 1 µs per read


def test_no_sleep_when_inside_spin_window():
    clk, p = make(period=0.0025, spin=3e-4)
    clk.stall(0.0025 - 1e-4)  # only 100 µs to go: spin only
    p.wait()
    assert clk.sleeps == []
    assert p.tick == 1


def test_zero_spin_sleeps_to_deadline():
    clk, p = make(period=0.001, spin=0.0)
    for _ in range(10):
        assert p.wait() == 0
    assert len(clk.sleeps) == 10


def test_late_but_within_one_period_is_not_a_skip():
    clk, p = make(period=0.0025)
    p.wait()
    clk.stall(0.0025 + 0.002)  # work overran into the next period, but not past its end
    assert p.wait() == 0
    assert p.tick == 2
    assert p.last_lateness == pytest.approx(0.002, abs=1e-5)
    # the following tick is back on the grid
    assert p.wait() == 0
    assert p.tick == 3
    assert clk.t - p.deadline(3) < 1e-5


def test_stall_skips_missed_periods_counts_them_and_realigns():
    clk, p = make(period=0.0025)
    for _ in range(10):
        p.wait()
    assert p.tick == 10
    clk.stall(0.100)  # a 100 ms VM stall: 40 periods
    skipped = p.wait()
    # deadline 11 was waited for; now is ~ deadline(10) + 100 ms => latest grid point is 50
    assert skipped == 39
    assert p.tick == 50
    assert p.missed == 39
    # lateness is measured from the first missed deadline: the full stall shows up in max
    assert p.last_lateness == pytest.approx(0.100 - 0.0025, abs=2e-5)
    assert p.stats.max == pytest.approx(0.0975, abs=2e-5)
    # no burst: the next wait really waits for deadline 51, on the original grid
    before = clk.t
    assert p.wait() == 0
    assert p.tick == 51
    assert clk.t >= p.deadline(51)
    assert clk.t - before > 0.002  # waited most of a period, did not return at once
    assert abs(clk.t - p.deadline(51)) < 1e-5
    assert p.missed == 39


def test_no_burst_after_stall_each_wait_blocks():
    """After a stall, the number of wake-ups equals elapsed grid periods minus skipped ones."""
    clk, p = make(period=0.00125)  # 800 Hz
    p.wait()
    clk.stall(0.137)
    p.wait()
    wakes = []
    for _ in range(20):
        assert p.wait() == 0
        wakes.append(clk.t)
    gaps = [b - a for a, b in itertools.pairwise(wakes)]
    assert all(g == pytest.approx(0.00125, abs=1e-5) for g in gaps)


def test_grid_is_absolute_no_drift():
    clk, p = make(period=1 / 400, step=3e-6)
    rnd = random.Random(1)
    for _ in range(4000):
        p.wait()
        clk.stall(rnd.uniform(0, 0.002))  # variable work inside the period
    assert p.missed == 0
    assert p.tick == 4000
    assert clk.t - p.deadline(4000) < 0.0021
    assert p.deadline(4000) == pytest.approx(p.start + 10.0, abs=1e-9)


def test_many_stalls_missed_total():
    clk, p = make(period=0.0025)
    expected = 0
    for stall_ms in (20, 50, 140, 33):
        p.wait()
        clk.stall(stall_ms / 1000)
        before = p.tick
        skipped = p.wait()
        assert p.tick - before == skipped + 1
        expected += skipped
        assert skipped == pytest.approx(stall_ms / 2.5 - 1, abs=1)
    assert p.missed == expected


def test_explicit_start_shares_a_grid():
    clk = FakeClock(t0=50.0)
    a = Pacer(0.0025, clock=clk, sleep=clk.sleep, start=40.0)
    # start lies far in the past: first wait skips to the current grid point
    skipped = a.wait()
    assert skipped > 0
    assert a.tick == int((clk.t - 40.0) // 0.0025)
    b_start = 40.0
    b = Pacer(0.00125, clock=clk, sleep=clk.sleep, start=b_start)
    b.wait()
    # both grids share the epoch: 800 Hz grid point 2k is the 400 Hz point k
    assert b.deadline(2 * a.tick) == pytest.approx(a.deadline(a.tick))


def test_pacer_rejects_bad_period():
    with pytest.raises(ValueError):
        Pacer(0.0)
    with pytest.raises(ValueError):
        Pacer(0.001, spin_s=-1)


def test_stats_exact_count_mean_max_and_percentiles():
    s = TimingStats()
    assert s.summary()["count"] == 0
    assert s.summary()["p50"] is None
    values = [i * 1e-6 for i in range(1, 1001)]  # 1 µs .. 1 ms
    random.Random(0).shuffle(values)
    for v in values:
        s.add(v)
    summ = s.summary()
    assert summ["count"] == 1000
    assert summ["max"] == pytest.approx(1e-3)
    assert summ["min"] == pytest.approx(1e-6)
    assert summ["mean"] == pytest.approx(sum(values) / 1000)
    assert summ["p50"] == pytest.approx(500e-6, rel=0.015)
    assert summ["p99"] == pytest.approx(990e-6, rel=0.015)
    assert set(summ) >= {"count", "p50", "p99", "max", "mean"}


def test_stats_percentile_clamped_and_nonpositive_values():
    s = TimingStats()
    for v in (0.0, -1e-6, 5e-10):
        s.add(v)
    summ = s.summary()
    assert summ["min"] == -1e-6
    assert summ["max"] == 5e-10
    assert summ["p99"] <= summ["max"]
    s.add(2.0)
    assert s.summary()["max"] == 2.0
    assert s.percentile(1.0) == 2.0
    s.add(1e9)  # beyond the top bin: clamped into the last one, max exact
    assert s.max == 1e9


def test_stats_fixed_memory_and_merge():
    a, b = TimingStats(), TimingStats()
    nbins = len(a._hist)
    for i in range(100_000):
        a.add(1e-5 * (1 + i % 7))
    assert len(a._hist) == nbins
    for _ in range(10):
        b.add(0.5)
    a.merge(b)
    assert a.count == 100_010
    assert a.max == 0.5
    assert a.percentile(0.5) == pytest.approx(4e-5, rel=0.015)
    assert math.isfinite(a.summary()["mean"])


def test_stats_rejects_bad_quantile():
    s = TimingStats()
    s.add(1e-3)
    with pytest.raises(ValueError):
        s.percentile(1.5)


def test_realtime_priority_never_raises():
    result = try_realtime_priority(10)
    assert isinstance(result, bool)
    assert try_realtime_priority(10_000) in (True, False)  # clamped or refused, no exception
    assert reset_normal_priority() in (True, False)


def test_stats_resolve_sub_microsecond_lateness():
    s = TimingStats()
    for _ in range(99):
        s.add(80e-9)  # a spinning pacer wakes within a clock read of the deadline
    s.add(40e-6)
    assert s.percentile(0.5) == pytest.approx(80e-9, rel=0.015)
    assert s.percentile(1.0) == pytest.approx(40e-6)


def test_warm_runs_in_the_spin_and_never_makes_the_wake_late():
    clk, p = make(period=0.0025, spin=3e-4)
    calls = []

    def warm():
        calls.append(clk.t)
        clk.stall(40e-6)  # a rehearsal of the node's hot path takes 40 µs

    p.warm = warm
    for k in range(1, 51):
        before = len(calls)
        p.wait()
        deadline = p.deadline(k)
        made = calls[before:]
        # several rehearsals per period, all inside the spin window, none past the deadline
        assert 4 <= len(made) <= 7
        assert all(deadline - 3e-4 - 1e-5 <= t < deadline for t in made)
        assert clk.t - deadline < 1e-5  # not late because of the rehearsals
    assert p.warm_calls == len(calls)
    assert p.missed == 0


def test_one_long_warm_call_does_not_stop_the_warm_up():
    clk, p = make(period=0.0025, spin=3e-4)
    durations = iter([250e-6] + [30e-6] * 1000)
    p.warm = lambda: clk.stall(next(durations))
    p.wait()
    first = p.warm_calls
    p.wait()
    assert first >= 1 and p.warm_calls - first >= 4


def test_idle_window_open_while_the_pacer_sleeps_and_closed_after():
    from hil.timing import IdleWindow

    clk = FakeClock()
    idle = IdleWindow(clk)
    seen = []

    def sleep(seconds):
        seen.append((idle._open.is_set(), idle._until))
        clk.sleep(seconds)

    p = Pacer(0.0025, spin_s=3e-4, clock=clk, sleep=sleep, idle=idle)
    for k in range(1, 4):
        p.wait()
        assert seen[-1][0] is True and seen[-1][1] == pytest.approx(p.deadline(k) - 3e-4)
        assert not idle._open.is_set()  # closed once the pacer is awake
    assert idle.opened == 3


def test_idle_window_wait_needs_room_and_gives_up_after_its_timeout():
    import threading
    import time

    from hil.timing import IdleWindow

    idle = IdleWindow()
    assert idle.wait(1e-4, timeout=0.02) is False  # never opened: the caller goes on
    result = {}

    def background():
        t0 = time.perf_counter()
        result["ok"] = idle.wait(5e-3, timeout=2.0)
        result["at"] = time.perf_counter() - t0

    th = threading.Thread(target=background)
    th.start()
    time.sleep(0.05)
    idle.open(time.perf_counter() + 1e-3)  # too short for 5 ms of work
    time.sleep(2e-3)
    idle.close()
    time.sleep(0.05)
    assert th.is_alive(), "work started in a window too short for it"
    idle.open(time.perf_counter() + 0.5)
    th.join(2.0)
    assert result["ok"] is True and result["at"] >= 0.1


_IDLE_CHECK = """
import os, threading
from hil.timing import background_threads_idle
started, stop = threading.Event(), threading.Event()
tid = {}
def worker():
    tid["t"] = threading.get_native_id()
    started.set()
    stop.wait(5)
th = threading.Thread(target=worker)
th.start()
started.wait(5)
me = threading.get_native_id()
policy = os.sched_getscheduler(me)
first = background_threads_idle(me)
print(first, os.sched_getscheduler(tid["t"]) == os.SCHED_IDLE, os.sched_getscheduler(me) == policy,
      background_threads_idle(me))
stop.set()
th.join()
"""


@pytest.mark.skipif(not hasattr(__import__("os"), "SCHED_IDLE"), reason="SCHED_IDLE is Linux only")
def test_background_threads_go_idle_and_the_loop_thread_does_not():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _IDLE_CHECK], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    changed, worker_idle, loop_unchanged, again = out.stdout.split()
    assert int(changed) >= 1 and worker_idle == "True" and loop_unchanged == "True"
    assert again == "0"  # nothing left to change


def test_a_stall_is_told_from_the_loops_own_work():
    """The host holding the process up adds no CPU time to the loop thread; a loop that computes
    through its deadlines does (hil.timing.stall_record)."""
    now, cpu = [0.0], [0.0]
    pacer = Pacer(1e-3, spin_s=0.0, clock=lambda: now[0], start=0.0, sleep=lambda s: now.__setitem__(0, now[0] + s),
                  cpu_clock=lambda: cpu[0])
    pacer.wait()
    now[0] += 0.050  # held up 50 ms, its thread off the CPU
    assert pacer.wait() == 49 and pacer.last_stall["own"] is False
    now[0] += 0.020
    cpu[0] += 0.020  # a 20 ms computation of its own
    assert pacer.wait() == 19 and pacer.last_stall["own"] is True
    assert [s["own"] for s in pacer.stalls] == [False, True]
    assert pacer.stalls[0]["wall_s"] == pytest.approx(0.050)  # since the wake-up before
