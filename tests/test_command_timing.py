"""The plant's timed commands, what it measures of them, and its watchdog: pure, no bus, no clock.

- :class:`TimedValve` integrates a step in pieces, split where a command takes effect: exactly
  what the RK4 pieces give, the newest command wins, nothing waits for a later step that is due.
- :class:`CommandTiming`: a deadline miss is a control period that brought no command, whoever
  the sender; latency from the sample's instant by the echoed counter, never negative.
- :class:`CommandWatchdog` closes the valve at the instant the window ends, not at a step edge.
"""

from __future__ import annotations

import math

import pytest

from hil.nodes.command_timing import CommandTiming
from hil.nodes.watchdog import CommandWatchdog
from hil.plant.model import Plant, PlantState
from hil.plant.timed import TimedValve
from hil.scenario import load_scenario

H, T = 1.25e-3, 2.5e-3


def _plant() -> Plant:
    s = load_scenario("paper-constant")
    p = Plant(s.plant_params, s.supply_profile(), s.plant_dt, PlantState(0.01, 0.02, 1.0e5))
    p.advance(1.7, 3)  # not at rest, not at time 0
    return p


def _pieces(plant: Plant, pieces) -> tuple[float, float, float]:
    """The state after RK4 pieces ``[(u, duration), ...]`` from the plant's present, by hand."""
    x, v, pl, t = plant.x, plant.x_dot, plant.p_load, plant.t
    for u, tau in pieces:
        g, s = plant._flow(u)
        x, v, pl = plant._rk4(g, s, x, v, pl, t, tau)
        t += tau
    return x, v, pl


def test_a_step_without_commands_is_one_rk4_step_with_the_held_voltage():
    a, b = _plant(), _plant()
    valve = TimedValve(a)
    valve.u = 1.7
    assert valve.step() == []
    b.advance(1.7, 1)
    assert a.state == b.state and a.steps == b.steps


def test_a_command_at_the_step_start_is_exactly_the_lockstep_step():
    a, b = _plant(), _plant()
    valve = TimedValve(a)
    valve.schedule(a.t, -3.0)
    assert valve.step() == [(b.t, -3.0)]
    b.advance(-3.0, 1)
    assert a.state == b.state  # bit for bit: hil simulate's step
    assert valve.u == -3.0 and a.u == -3.0


@pytest.mark.parametrize("tau", [1e-6, 0.1e-3, 0.625e-3, 1.2e-3])
def test_a_command_inside_the_step_takes_effect_at_its_instant(tau):
    a = _plant()
    want = _pieces(a, [(1.7, tau), (4.0, H - tau)])
    valve = TimedValve(a)
    valve.u = 1.7
    t0 = a.t
    valve.schedule(t0 + tau, 4.0)
    assert valve.step() == [(t0 + tau, 4.0)]
    assert a.state == pytest.approx(want, rel=1e-12, abs=1e-15)
    assert a.d_applied == pytest.approx(0.9)  # the true d(u) of the voltage now in force
    whole_old, whole_new = _plant(), _plant()
    whole_old.advance(1.7, 1)
    whole_new.advance(4.0, 1)
    # the later the command, the closer to a step held at the old voltage
    assert abs(a.x_dot - whole_old.x_dot) < abs(whole_new.x_dot - whole_old.x_dot)


def test_several_commands_in_a_step_each_from_its_instant_the_newest_winning():
    a = _plant()
    want = _pieces(a, [(1.7, 0.2e-3), (3.0, 0.5e-3), (-2.0, H - 0.7e-3)])
    valve = TimedValve(a)
    valve.u = 1.7
    t0 = a.t
    valve.schedule(t0 + 0.7e-3, -2.0)  # scheduled out of order: applied in time order
    valve.schedule(t0 + 0.2e-3, 3.0)
    assert [u for _, u in valve.step()] == [3.0, -2.0]
    assert a.state == pytest.approx(want, rel=1e-12, abs=1e-15)
    assert valve.u == -2.0


def test_a_command_at_or_after_the_step_end_waits_for_its_step():
    a = _plant()
    valve = TimedValve(a)
    t1 = a.t0 + (a.steps + 1) * a.dt
    valve.schedule(t1, 2.0)
    valve.schedule(t1 + 0.3e-3, 2.5)
    assert valve.step() == [] and valve.u == 0.0 and valve.pending == 2
    assert [u for _, u in valve.step()] == [2.0, 2.5]


def test_a_command_for_a_time_already_integrated_takes_effect_at_once_and_is_counted():
    a = _plant()
    valve = TimedValve(a)
    assert valve.schedule(a.t - 1e-3, 2.0) == a.t
    assert valve.clamped == 1
    assert valve.step() == [(a.t - a.dt, 2.0)]


def test_the_watchdog_closes_the_valve_at_its_instant_unless_a_command_comes_first():
    a = _plant()
    want = _pieces(a, [(1.7, 0.4e-3), (0.0, H - 0.4e-3)])
    valve = TimedValve(a)
    valve.u = 1.7
    t0 = a.t
    assert valve.step(close_at=t0 + 0.4e-3) == []
    assert a.state == pytest.approx(want, rel=1e-12, abs=1e-15) and valve.u == 0.0
    b = _plant()
    valve = TimedValve(b)
    valve.u = 1.7
    valve.schedule(b.t + 0.3e-3, 2.0)  # before the watchdog's instant: the valve stays open
    valve.step(close_at=b.t + 0.4e-3)
    assert valve.u == 2.0


# --------------------------------------------------------------------------------- timing


def _steady(timing: CommandTiming, n: int, t0: float = 0.0, latency: float = 0.2e-3, jitter=None) -> float:
    """n control periods: a sample every H, a command answering each second one."""
    t = t0
    for k in range(n):
        c = (2 * k) % 16
        timing.sample_sent(c, t)
        timing.sample_sent((c + 1) % 16, t + H)
        timing.command(t + latency + (jitter(k) if jitter else 0.0), c)
        t += T
    return t


def test_commands_every_period_are_no_misses_and_their_figures_are_exact():
    timing = CommandTiming(T, 1e-3, T)
    end = _steady(timing, 400)
    timing.finish(end, peer_stopped=False)
    s = timing.summary()
    assert s["deadline_misses"] == 0 and s["control_periods"] == 400 and s["commands"] == 400
    assert s["latency_s"]["min"] == pytest.approx(0.2e-3) and s["latency_s"]["max"] == pytest.approx(0.2e-3)
    assert s["command_interval_s"]["p50"] == pytest.approx(T, rel=0.01)
    assert s["command_interval_jitter_s"]["max"] == pytest.approx(0.0, abs=1e-12)
    assert s["commands_over_budget"] == 0 and s["commands_unmatched"] == 0


@pytest.mark.parametrize("gap_ms, misses", [(3.4, 0), (3.6, 1), (5.0, 1), (6.0, 1), (6.1, 2), (7.6, 2), (25.0, 9)])
def test_a_miss_is_a_period_that_brought_no_command(gap_ms, misses):
    """Commands due at +2.5, +5.0, ... ms after the previous one, each missed once it is 1 ms overdue."""
    due = []
    timing = CommandTiming(T, 1e-3, T, on_miss=lambda t, kind: due.append((t, kind)))
    timing.sample_sent(0, 0.0)
    timing.command(0.1e-3, 0)
    timing.sample_sent(1, 0.0)
    timing.command(0.1e-3 + gap_ms * 1e-3, 1)
    assert timing.deadline_misses == misses
    assert [t for t, _ in due] == pytest.approx([0.1e-3 + j * T for j in range(1, misses + 1)])
    assert {kind for _, kind in due} <= {"late"}
    if misses:
        ((t, kind, n, gap),) = timing.miss_details
        assert (kind, n) == ("late", misses) and gap == pytest.approx(gap_ms * 1e-3)


def test_a_miss_in_a_host_stall_of_the_plant_is_of_kind_stall():
    timing = CommandTiming(T, 1e-3, T)
    timing.command(0.0, 0)
    timing.stalled(5e-3, 30e-3)
    timing.command(32e-3, 1)
    timing.command(60e-3, 2)
    assert timing.misses_by_kind() == {"stall": 12, "late": 10}


def test_silence_at_the_end_counts_unless_the_controller_said_it_stopped():
    for stopped, misses, periods in ((False, 3, 5), (True, 0, 2)):
        timing = CommandTiming(T, 1e-3, T)
        timing.command(0.0, 0)
        timing.command(T, 1)
        timing.finish(T + 9e-3, peer_stopped=stopped)
        assert (timing.deadline_misses, timing.control_periods) == (misses, periods)


def test_latency_is_from_the_instant_of_the_sample_the_echo_names():
    timing = CommandTiming(T, 1e-3, 0.5e-3)
    for i in range(40):  # 40 samples: the counter wrapped twice
        timing.sample_sent(i % 16, i * H)
    assert timing.command(39 * H + 0.3e-3, 39 % 16) == pytest.approx(39 * H)  # the newest of its counter
    assert timing.command(39 * H + 0.4e-3, 38 % 16) == pytest.approx(38 * H)  # an older one: still its own
    assert timing.command(39 * H + 0.5e-3, 8) == pytest.approx(24 * H)  # 15 samples back
    lat = timing.latency.summary()
    assert lat["min"] == pytest.approx(0.3e-3) and lat["max"] == pytest.approx(15 * H + 0.5e-3)
    assert timing.over_budget == 2
    timing.command(39 * H + 0.6e-3, 15)
    assert timing.unmatched == 0
    fresh = CommandTiming(T, 1e-3, T)
    fresh.command(0.1, 3)  # no sample sent yet: unmatched, no latency
    assert fresh.unmatched == 1 and fresh.latency.count == 0


def test_latency_is_never_negative_under_jitter():
    timing = CommandTiming(T, 1e-3, T)
    _steady(timing, 2000, latency=0.05e-3, jitter=lambda k: 0.04e-3 * math.sin(k))
    assert timing.latency.summary()["min"] >= 0.0


# --------------------------------------------------------------------------------- watchdog


def test_the_watchdog_trips_a_window_after_the_last_command_inside_the_step():
    wd = CommandWatchdog(10e-3, H)
    assert wd.close_at(0.0, H, None) is None  # no command yet: booting, the valve is closed anyway
    wd.commanded(0.3e-3)
    t = 0.0
    while (close := wd.close_at(t, t + H, None)) is None:
        wd.stepped(True)
        t += H
    assert close == pytest.approx(10.3e-3) and t <= close < t + H
    wd.trip(close)
    assert wd.trips[0]["since_last_command_ms"] == pytest.approx(10.0)
    assert wd.close_at(t + H, t + 2 * H, None) is None  # tripped once
    assert wd.commanded(t + 1.5 * H) and wd.recoveries == 1


def test_a_command_before_the_instant_keeps_the_valve_open():
    wd = CommandWatchdog(10e-3, H)
    wd.commanded(0.0)
    for _ in range(8):
        wd.stepped(True)
    assert wd.close_at(8 * H, 9 * H, first_command=9.9e-3) is None
    assert wd.close_at(8 * H, 9 * H, first_command=10.1e-3) == pytest.approx(10e-3)


def test_a_host_stall_alone_never_trips_the_watchdog():
    """40 steps skipped in a stall, then the plant runs again: it waits for half a window of its own steps."""
    wd = CommandWatchdog(10e-3, H)
    wd.commanded(0.0)
    t = 0.0
    for _ in range(40):
        assert wd.close_at(t, t + H, None) is None
        wd.stepped(False)
        t += H
    assert wd.close_at(t, t + H, None) is None
    for _ in range(3):
        wd.stepped(True)
        t += H
    assert wd.close_at(t, t + H, None) == pytest.approx(t)  # the 4th step the plant ran: 5 ms of its own


def test_after_a_stall_the_controller_gets_half_a_window_whatever_came_before():
    """3 steps ran after the last command, then a stall: the steps before it do not count."""
    wd = CommandWatchdog(10e-3, H)
    wd.commanded(0.0)
    t = 0.0
    for ran in [True] * 3 + [False] * 40 + [True] * 3:
        assert wd.close_at(t, t + H, None) is None
        wd.stepped(ran)
        t += H
    assert wd.close_at(t, t + H, None) == pytest.approx(t)
