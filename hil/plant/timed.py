"""The valve voltage as a function of sim time: commands that take effect at their own instants.

A valve driver applies each command the moment it arrives, whatever the controller's rate or
phase. :class:`TimedValve` keeps the commands scheduled at their arrival times (sim time) and
integrates each plant step piecewise: the RK4 step is split at every instant inside it where the
voltage changes (a command, or the watchdog closing the valve), so the physics sees the true
transport and compute delay to the resolution of floating point, not of the step.

Pure: no clock, no bus. The plant node turns receive timestamps into sim time and schedules; the
in-process lockstep model of a transport delay (``--latency``) schedules at sample time + delay.
"""

from __future__ import annotations

import bisect

from .model import Plant


class TimedValve:
    """Scheduled valve commands in front of a :class:`Plant`. The newest command wins."""

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self.u = 0.0  # the voltage in force at plant.t (0 V: the valve is closed until the first command)
        self._times: list[float] = []  # effect times of the pending commands, ascending
        self._volts: list[float] = []
        self.clamped = 0  # commands scheduled for a time already integrated: they took effect at once

    def schedule(self, t: float, u: float) -> float:
        """Make ``u`` the valve voltage from sim time ``t`` on; returns the time it will take effect.

        A time before the plant's present (already integrated) is moved to the present and
        counted in :attr:`clamped`. Commands at one instant take effect in the order scheduled.
        """
        now = self.plant.t
        if t < now:
            t = now
            self.clamped += 1
        i = bisect.bisect_right(self._times, t)
        self._times.insert(i, t)
        self._volts.insert(i, u)
        return t

    @property
    def pending(self) -> int:
        return len(self._times)

    def next_time(self) -> float | None:
        """The effect time of the earliest pending command."""
        return self._times[0] if self._times else None

    def step(self, close_at: float | None = None) -> list[tuple[float, float]]:
        """Integrate one plant step; returns the ``(time, voltage)`` of the commands that took effect in it.

        ``close_at``: an instant in the step at which the valve is driven to 0 V (the watchdog),
        unless a command takes effect before it. Commands at or after the step's end wait for a
        later step.
        """
        plant = self.plant
        times = self._times
        t1 = plant.t0 + (plant.steps + 1) * plant.dt
        if close_at is None and (not times or times[0] >= t1):  # the usual case: nothing changes
            plant.advance(self.u, 1)
            return []
        t0 = plant.t
        n = bisect.bisect_left(times, t1)
        applied = list(zip(times[:n], self._volts[:n], strict=True))
        del times[:n], self._volts[:n]
        events = applied
        if close_at is not None and close_at < t1 and (not applied or close_at < applied[0][0]):
            events = [(max(close_at, t0), 0.0), *applied]
        u, last = self.u, t0
        segments = []
        for te, ue in events:
            if te > last:
                segments.append((u, te - last))
                last = te
            u = ue
        segments.append((u, t1 - last))
        plant.advance_split(segments)
        self.u = u
        return applied
