"""The plant's command watchdog: no valid command for a while closes the valve (0 V).

It trips ``window_s`` after the last command took effect, at that instant inside the plant step
(the step is split there, see :class:`hil.plant.timed.TimedValve`), unless a command comes first.
A host stall alone never trips it: after the plant skipped steps in a stall, it waits for half a
window of steps it ran before the valve may close (the whole host stalls, so the controller could
not answer during the skipped steps, and may resume after the plant; the voltage is held through
them). A command that takes effect brings the valve back.
"""

from __future__ import annotations


class CommandWatchdog:
    def __init__(self, window_s: float, step_s: float) -> None:
        self.window = window_s
        self.h = step_s
        self.last: float | None = None  # when the last command took effect
        self.ran_since = 0  # steps the plant ran since then and since the last stall
        self.skipped_since = 0
        self.tripped = False
        self.trips: list[dict] = []
        self.recoveries = 0

    def close_at(self, t0: float, t1: float, first_command: float | None) -> float | None:
        """The instant in the step [t0, t1) at which the valve closes, or None.

        ``first_command``: when the first command pending for this step takes effect (None: none).
        """
        if self.last is None or self.tripped:
            return None
        due = self.last + self.window
        if due >= t1 or (first_command is not None and first_command <= due):
            return None
        if (self.ran_since + 1) * self.h < 0.5 * self.window:  # this step included
            return None  # a host stall just ended: the controller gets half a window to answer
        return max(due, t0)

    def stepped(self, ran: bool) -> None:
        """A plant step was integrated; ``ran`` False when it was one of a stall's skipped steps."""
        if ran:
            self.ran_since += 1
        else:
            self.skipped_since += 1
            self.ran_since = 0

    def trip(self, t: float) -> None:
        self.tripped = True
        self.trips.append({
            "t": t,
            "since_last_command_ms": 1e3 * (t - self.last),
            "stalled_ms": 1e3 * self.skipped_since * self.h,  # of that silence: host stalls
        })

    def commanded(self, t: float) -> bool:
        """A command took effect at ``t``; True if it ends a trip."""
        self.last = t
        self.ran_since = self.skipped_since = 0
        if self.tripped:
            self.tripped = False
            self.recoveries += 1
            return True
        return False
