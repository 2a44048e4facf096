"""The sensor plausibility check in isolation: consistent signals pass, a stuck one trips, a gap
in the samples is not taken for a fault."""

import math

from firmware_sim import plausibility as pl

P = pl.PlausibilityParams()
T = 2.5e-3


def feed(state, samples):
    for s in samples:
        state = pl.check(P, state, *s)
    return state


def oscillation(t0, n, amp=2e-4, w=130.0, dt=T):
    """x, x', x'' of a 20 Hz oscillation (the hydraulic mode after a valve slams shut), sampled."""
    return [(t0 + k * dt, amp * math.sin(w * (t0 + k * dt)), amp * w * math.cos(w * (t0 + k * dt)),
             -amp * w * w * math.sin(w * (t0 + k * dt))) for k in range(n)]


def test_consistent_signals_never_trip():
    s = feed(pl.INITIAL, [(k * T, 0.5 * math.sin(0.1 * k * T), 0.05 * math.cos(0.1 * k * T),
                           -0.005 * math.sin(0.1 * k * T)) for k in range(4000)])
    assert not s.fault and s.trips == 0
    assert abs(s.position_residual) < 1e-6 and abs(s.velocity_residual) < 1e-6


def test_a_stuck_position_trips_after_trip_after_samples_and_clears_after_recover_after():
    moving = [(k * T, 0.05 * k * T, 0.05, 0.0) for k in range(20)]
    s = feed(pl.INITIAL, moving)
    assert not s.fault
    stuck_x = moving[-1][1]
    out = []
    for k in range(20, 40):
        s = pl.check(P, s, k * T, stuck_x, 0.05, 0.0)
        out.append(s.fault)
    # the residual grows by 0.125 mm a sample once the window holds the stuck samples: over 0.1 mm from
    # the first one, and the trip comes trip_after samples later
    assert out.index(True) == P.trip_after - 1 and s.trips == 1
    at_rest = [(k * T, stuck_x, 0.0, 0.0) for k in range(40, 40 + P.recover_after + P.window)]
    s = feed(s, at_rest)
    assert not s.fault and s.trips == 1


def test_a_gap_restarts_the_window_and_is_not_a_fault():
    s = feed(pl.INITIAL, oscillation(0.0, 40))
    assert not s.fault
    # a 30 ms gap inside a fast transient: a trapezoid across it would be off by far more than the tolerance
    s = feed(s, oscillation(40 * T + 0.030, 40))
    assert not s.fault and s.over == 0 and s.trips == 0


def test_without_the_gap_rule_the_same_samples_would_trip():
    # the check that the test above means something: the same gap, with a window that spans it
    p = pl.PlausibilityParams(max_gap_s=1.0)
    s = pl.INITIAL
    for smp in oscillation(0.0, 40) + oscillation(40 * T + 0.030, 40):
        s = pl.check(p, s, *smp)
    assert s.trips >= 1
