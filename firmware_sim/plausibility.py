"""Sensor plausibility: do x, x' and x'' agree with each other? Pure, fixed-size state.

E2E protection proves a frame arrived intact, not that its values are true: a sensor stuck at
one value, with a valid CRC and counter, passes every bus check. Production firmware therefore
checks the signals against each other. Over the last ``window`` samples it compares the change
of x with the integral of x', and the change of x' with the integral of x'' (trapezoids, on the
samples' own times):

    r_x = x_k - x_(k-W) - integral of x' dt,    r_v = x'_k - x'_(k-W) - integral of x'' dt

A consistent sensor keeps both near zero. In the paper's 130 s run with the DBC's quantization
they stay under 2.2 um and 0.18 mm/s (20 ms window). The tolerances are 45 and 28 times that.
The check trips after ``trip_after`` samples in a row out of tolerance, because a single sample
that arrived late skews only the newest segment. It clears after ``recover_after`` samples in a
row within tolerance. A piston at rest with its valve closed looks consistent with a frozen
sensor, so clearing is a retry: driven again, a sensor still stuck trips again within a few
samples.

A constant bias (an offset) keeps x, x' and x'' consistent: no check between them can see it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple


@dataclass(frozen=True)
class PlausibilityParams:
    window: int = 8  # samples compared: 20 ms at 400 Hz
    position_tolerance_m: float = 1e-4
    velocity_tolerance_m_s: float = 5e-3
    trip_after: int = 3
    recover_after: int = 100  # 0.25 s at 400 Hz
    max_gap_s: float = 7.5e-3  # three control periods
    enabled: bool = True


class Sample(NamedTuple):
    t: float
    x: float
    v: float
    a: float
    int_v: float  # the integrals of x' and x'' since the first sample, by trapezoids
    int_a: float


class PlausibilityState(NamedTuple):
    samples: tuple[Sample, ...]  # the last window + 1 samples, oldest first
    over: int  # samples in a row out of tolerance
    under: int  # samples in a row within tolerance
    fault: bool
    position_residual: float
    velocity_residual: float
    trips: int


INITIAL = PlausibilityState((), 0, 0, False, 0.0, 0.0, 0)


def check(params: PlausibilityParams, state: PlausibilityState, t: float, x: float, v: float,
          a: float) -> PlausibilityState:
    """Take in one sample taken at time ``t``; the new state (``fault`` says whether to trust the sensor)."""
    if not params.enabled:
        return state
    samples = state.samples
    if samples:
        last = samples[-1]
        dt = t - last.t
        if dt <= 0.0:  # the same sample again, or time ran back: nothing to compare
            return state
        if dt > params.max_gap_s:  # the window starts again after the gap; the verdict so far stands
            return state._replace(samples=(Sample(t, x, v, a, 0.0, 0.0),))
        new = Sample(t, x, v, a, last.int_v + 0.5 * (v + last.v) * dt, last.int_a + 0.5 * (a + last.a) * dt)
    else:
        new = Sample(t, x, v, a, 0.0, 0.0)
    samples = (samples + (new,))[-(params.window + 1):]
    if len(samples) <= params.window:
        return state._replace(samples=samples)
    first = samples[0]
    r_x = (x - first.x) - (new.int_v - first.int_v)
    r_v = (v - first.v) - (new.int_a - first.int_a)
    bad = abs(r_x) > params.position_tolerance_m or abs(r_v) > params.velocity_tolerance_m_s
    over = state.over + 1 if bad else 0
    under = 0 if bad else state.under + 1
    fault, trips = state.fault, state.trips
    if not fault and over >= params.trip_after:
        fault, trips = True, trips + 1
    elif fault and under >= params.recover_after:
        fault = False
    return PlausibilityState(samples, over, under, fault, r_x, r_v, trips)
