"""What the plant measures of the commands it receives, the same whoever sends them.

All times are the plant's sim time, in seconds: in real time a frame's receive timestamp on the
plant's clock less the plant's origin, in lockstep the modelled arrival (sample time + latency).

- **Deadline miss**: a control period that brought the plant no new command. Between two
  commands that arrive ``gap`` apart, the periods whose command would have been due at
  ``previous + j * T`` (j >= 1) and had not come ``tolerance`` later are missed:
  ``ceil((gap - tolerance) / T) - 1`` of them. Silence at the end of a run counts the same way,
  unless the controller said it stopped. A miss while the plant stalled (it skipped steps inside
  the gap) is of kind ``stall``, otherwise ``late``. The stall itself is reported as the host's or
  the plant's own (:func:`hil.timing.stall_record`), but the miss counts as ``stall`` either way: a
  hypervisor that takes the CPU without accounting steal time looks like the loop's own work.
- **Latency**: from the instant the sample a command echoes was taken (its step's grid time) to
  the command's arrival. The echo is the sample frame's 4-bit alive counter; the newest sample with
  that counter sent before the command is the one it answers, so latencies up to 16 sensor periods
  are measured. Commands over ``budget`` are counted apart from misses.
- **Interval** between successive commands, and its jitter ``|interval - T|``.
"""

from __future__ import annotations

import math
from collections import deque

from ..timing import TimingStats

MAX_MISS_DETAILS = 10_000
STALL, LATE = "stall", "late"
SAMPLES_KEPT = 32  # sample instants remembered for the echo: two wraps of the 4-bit counter


class CommandTiming:
    def __init__(self, control_period_s: float, tolerance_s: float, budget_s: float, on_miss=None) -> None:
        self.T = control_period_s
        self.on_miss = on_miss  # called with (time the missed command was due, kind) for each
        self.tolerance = tolerance_s
        self.budget = budget_s
        self._samples: deque[tuple[int, float]] = deque(maxlen=SAMPLES_KEPT)  # (counter, sample time)
        self.latency = TimingStats()
        self.interval = TimingStats()
        self.interval_jitter = TimingStats()
        self.commands = 0
        self.unmatched = 0  # commands whose echoed counter matched no recent sample
        self.over_budget = 0
        self.first: float | None = None  # arrival of the first command
        self.last: float | None = None
        self.deadline_misses = 0
        self.misses_in_stalls = 0
        self.miss_details: list[tuple[float, str, int, float]] = []  # (t, kind, periods, gap), the first ones
        self._stalls: deque[tuple[float, float]] = deque(maxlen=64)  # (start, end) of recent stalls
        self.stalls: list[tuple[float, float, bool]] = []  # (start, end, own), the first ones, for the summary
        self.last_latency = math.nan
        self.ended_at: float | None = None
        self.peer_stopped = False

    # -- inputs -------------------------------------------------------------------------------

    def sample_sent(self, counter: int, t_sample: float) -> None:
        self._samples.append((counter, t_sample))

    def stalled(self, t0: float, t1: float, own: bool = False) -> None:
        """The plant skipped its steps from t0 to t1: its host held it up, or (``own``) its loop
        thread's clock ran through it."""
        self._stalls.append((t0, t1))
        if len(self.stalls) < MAX_MISS_DETAILS:
            self.stalls.append((t0, t1, own))

    def sample_time(self, echo: int, before: float = math.inf) -> float | None:
        """The time of the newest sample with alive counter ``echo`` taken at or before ``before``."""
        for counter, ts in reversed(self._samples):
            if counter == echo and ts <= before:
                return ts
        return None

    def command(self, t: float, echo: int) -> float | None:
        """A command arrived at ``t`` echoing sample counter ``echo``; returns its sample's time."""
        t_sample = self.sample_time(echo, t)
        self.commands += 1
        if t_sample is None:
            self.unmatched += 1
        else:
            lat = t - t_sample
            self.last_latency = lat
            self.latency.add(lat)
            if lat > self.budget:
                self.over_budget += 1
        if self.last is None:
            self.first = t
        else:
            gap = t - self.last
            self.interval.add(gap)
            self.interval_jitter.add(abs(gap - self.T))
            self._count(self.last, t, math.ceil((gap - self.tolerance) / self.T - 1e-9) - 1)
        self.last = t
        return t_sample

    def finish(self, t_end: float, peer_stopped: bool) -> None:
        """The run ended at ``t_end``: count the silence since the last command, unless the
        controller had said it stopped."""
        self.ended_at = t_end
        self.peer_stopped = peer_stopped
        if self.last is not None and not peer_stopped:
            self._count(self.last, t_end, math.floor((t_end - self.last - self.tolerance) / self.T + 1e-9))

    def _count(self, t0: float, t1: float, n: int) -> None:
        if n <= 0:
            return
        kind = STALL if any(a < t1 and t0 < b for a, b in self._stalls) else LATE
        if self.on_miss is not None:
            for j in range(1, n + 1):
                self.on_miss(t0 + j * self.T, kind)
        self.deadline_misses += n
        if kind == STALL:
            self.misses_in_stalls += n
        if len(self.miss_details) < MAX_MISS_DETAILS:
            self.miss_details.append((t1, kind, n, t1 - t0))

    # -- results ------------------------------------------------------------------------------

    @property
    def control_periods(self) -> int:
        """The commands the plant expected: one per control period from the first command to the
        last one when the controller said it stopped, else to the end of the run."""
        if self.first is None:
            return 0
        if self.ended_at is None or self.peer_stopped:
            return 1 + int(math.floor((self.last - self.first) / self.T + 0.5))
        return max(1, int(math.ceil((self.ended_at - self.first) / self.T - 1e-9)))

    def misses_by_kind(self) -> dict[str, int]:
        return {STALL: self.misses_in_stalls, LATE: self.deadline_misses - self.misses_in_stalls}

    def summary(self) -> dict:
        periods = self.control_periods
        return {
            "deadline_misses": self.deadline_misses,
            "control_periods": periods,
            "deadline_miss_percent": 100.0 * self.deadline_misses / periods if periods else 0.0,
            "deadline_misses_in_stalls": self.misses_in_stalls,
            "deadline_misses_by_kind": self.misses_by_kind(),
            "deadline_miss_details": [{"t_s": t, "kind": k, "periods": n, "gap_s": g}
                                      for t, k, n, g in self.miss_details],
            "host_stalls_s": [(a, b) for a, b, own in self.stalls if not own],
            "own_stalls_s": [(a, b) for a, b, own in self.stalls if own],
            "deadline_definition": (f"a control period that brought the plant no new command: a gap between "
                                    f"commands of more than {self.T * 1e3:g} ms + {self.tolerance * 1e3:g} ms"),
            "miss_tolerance_s": self.tolerance,
            "commands": self.commands,
            "commands_unmatched": self.unmatched,
            "latency_s": self.latency.summary(),
            "latency_budget_s": self.budget,
            "commands_over_budget": self.over_budget,
            "command_interval_s": self.interval.summary(),
            "command_interval_jitter_s": self.interval_jitter.summary(),
        }
