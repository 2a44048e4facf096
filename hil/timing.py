"""Real-time pacing and timing statistics.

The plant emulator runs at 800 Hz and the firmware at 400 Hz, each in its own process. On this
kind of machine a plain ``time.sleep`` to the deadline wakes about 0.1 ms late with a p99 of
milliseconds; sleeping until shortly before the deadline and spinning on ``perf_counter`` for the
last few hundred microseconds brings the p99 to about 10-15 µs, and SCHED_FIFO below 2 µs. The
whole VM also stalls for 20-140 ms now and then: the pacer then skips the missed periods and counts
them instead of running a burst of back-to-back iterations.

On Linux ``time.perf_counter`` is ``CLOCK_MONOTONIC``, which is system-wide: several processes can
share one grid by passing the same ``start`` value.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable

__all__ = ["IdleWindow", "Pacer", "TimingStats", "background_threads_idle", "reset_normal_priority",
           "stall_record", "try_realtime_priority"]


class TimingStats:
    """Fixed-memory statistics of a stream of durations (lateness, jitter, latency), in seconds.

    Count, mean, min and max are exact. Percentiles come from a histogram with logarithmic bins,
    :attr:`BINS_PER_DECADE` per decade from 1 ns to 1000 s, so a percentile is within about
    ±0.6 % of the true sample value (clamped to [min, max]). Values below 1 ns, including zero
    and negative values, fall into the first bin. :meth:`add` costs well under a microsecond and
    allocates nothing; memory does not grow with the number of samples.
    """

    BINS_PER_DECADE = 200
    LOW_DECADE = -9  # 1 ns
    HIGH_DECADE = 3  # 1000 s

    __slots__ = ("count", "total", "min", "max", "_hist", "_nbins")

    def __init__(self) -> None:
        self._nbins = (self.HIGH_DECADE - self.LOW_DECADE) * self.BINS_PER_DECADE + 1
        self.reset()

    def reset(self) -> None:
        self.count = 0
        self.total = 0.0
        self.min = math.inf
        self.max = -math.inf
        self._hist = [0] * self._nbins

    def add(self, seconds: float) -> None:
        """Record one duration in seconds."""
        self.count += 1
        self.total += seconds
        if seconds > self.max:
            self.max = seconds
        if seconds < self.min:
            self.min = seconds
        if seconds > 1e-9:
            i = int((math.log10(seconds) + 9.0) * 200.0)  # -LOW_DECADE, BINS_PER_DECADE
            if i >= self._nbins:
                i = self._nbins - 1
            self._hist[i] += 1
        else:
            self._hist[0] += 1

    def merge(self, other: TimingStats) -> None:
        """Add all samples of ``other`` into this one."""
        self.count += other.count
        self.total += other.total
        self.min = min(self.min, other.min)
        self.max = max(self.max, other.max)
        for i, n in enumerate(other._hist):
            if n:
                self._hist[i] += n

    def percentile(self, q: float) -> float | None:
        """The ``q``-quantile (0..1, nearest rank) or None without samples."""
        if self.count == 0:
            return None
        if not 0.0 <= q <= 1.0:
            raise ValueError(f"quantile must be within 0..1, got {q}")
        rank = max(1, math.ceil(q * self.count))
        seen = 0
        for i, n in enumerate(self._hist):  # noqa: B007 - i is used after the loop
            seen += n
            if seen >= rank:
                break
        # geometric centre of the bin
        value = 10.0 ** ((i + 0.5) / self.BINS_PER_DECADE + self.LOW_DECADE)
        return min(max(value, self.min), self.max)

    @property
    def mean(self) -> float | None:
        return self.total / self.count if self.count else None

    def summary(self) -> dict[str, float | int | None]:
        """``count``, ``mean``, ``min``, ``p50``, ``p99``, ``max`` (seconds; None without samples)."""
        empty = self.count == 0
        return {
            "count": self.count,
            "mean": self.mean,
            "min": None if empty else self.min,
            "p50": self.percentile(0.50),
            "p99": self.percentile(0.99),
            "max": None if empty else self.max,
        }

    def format_us(self) -> str:
        """One line, microseconds: ``n=... p50=... p99=... max=... mean=...``."""
        s = self.summary()
        if not s["count"]:
            return "n=0"
        return "n={} p50={:.1f}µs p99={:.1f}µs max={:.1f}µs mean={:.1f}µs".format(
            s["count"], s["p50"] * 1e6, s["p99"] * 1e6, s["max"] * 1e6, s["mean"] * 1e6
        )


class IdleWindow:
    """When a paced loop thread is idle, for a background thread of the same process.

    The loop's :class:`Pacer` opens the window when it goes to sleep, up to the moment it will
    start spinning before the next deadline, and closes it when it wakes. A background thread
    (the telemetry flusher) calls :meth:`wait` before each piece of work that holds the GIL, so
    that the work runs while the loop sleeps and not while it computes: in CPython a thread that
    holds the GIL delays the loop thread's wake-up by as long as it holds it.

    Never opened (a loop that is not paced, lockstep), :meth:`wait` returns after ``timeout``.
    """

    def __init__(self, clock: Callable[[], float] = time.perf_counter) -> None:
        self._clock = clock
        #: the loop thread: the one that creates the window
        self.loop_tid = threading.get_native_id()
        self._open = threading.Event()
        self._until = 0.0
        self.opened = 0  # windows opened by the loop

    def open(self, until: float) -> None:
        """Loop thread: idle from now until clock time ``until``."""
        self._until = until
        self.opened += 1
        self._open.set()

    def close(self) -> None:
        """Loop thread: busy from now on."""
        self._open.clear()
        self._until = 0.0

    def wait(self, need_s: float, timeout: float) -> bool:
        """Background thread: wait for an open window with ``need_s`` left in it.

        True when there is one; False after ``timeout`` seconds without (the caller goes on
        anyway: a loop that never sleeps must not stop the background work for good).
        """
        clock = self._clock
        give_up = clock() + timeout
        while True:
            now = clock()
            left = give_up - now
            if left <= 0:
                return False
            if not self._open.wait(left):
                return False
            now = clock()
            until = self._until
            if now + need_s <= until:
                return True
            # too little of this window left: let it pass, then look again
            time.sleep(max(until - now, 0.0) + 20e-6)


MAX_STALLS = 10_000


def stall_record(at: float, wall_s: float, cpu_s: float, periods: int) -> dict:
    """What a loop knows of a stall it woke from: when, how long, how much of it was its own work.

    The loop thread's own CPU time (``time.thread_time``) tells the two apart: a host that held the
    process up (a stalled VM, SIGSTOP) adds next to none, while a loop that blocked itself in a long
    computation spent the stall on the CPU. ``own`` is True when the thread ran for more than half
    of the stall.
    """
    return {"at": at, "wall_s": wall_s, "cpu_s": cpu_s, "periods": periods, "own": cpu_s > 0.5 * wall_s}


class Pacer:
    """Periodic wall-clock pacer: sleep until shortly before the deadline, then spin on
    ``clock`` for the last ``spin_s`` (default 300 µs).

    Deadlines lie on a fixed grid ``start + k * period_s``; they are computed by multiplication, so
    there is no drift. :attr:`tick` is the index ``k`` of the current period: 0 before the first
    :meth:`wait`, then the index of the deadline the last :meth:`wait` returned for.

    After a stall longer than a period, :meth:`wait` does not burst to catch up: it returns once,
    at once, for the latest grid point that has passed, and counts the periods in between as
    missed (:attr:`missed`). The grid stays the original one.

    Lateness (wake-up time minus the deadline waited for) is recorded into :attr:`stats`; after a
    stall it is the full stall, measured from the first missed deadline.

    ``warm``, if given, is called over and over during the spin instead of just reading the clock,
    as long as another call fits before the deadline (twice the last call's
    duration). A node passes the rehearsal of its hot path: code that runs right after a sleep
    runs cold (caches and branch predictors), and rehearsing it in the last few hundred
    microseconds brings the work after the deadline back to nearly its warm cost
    (docs/benchmarks.md).

    ``clock`` and ``sleep`` can be replaced, e.g. by a fake clock in tests.
    """

    def __init__(
        self,
        period_s: float,
        spin_s: float = 3e-4,
        clock: Callable[[], float] = time.perf_counter,
        start: float | None = None,
        sleep: Callable[[float], object] = time.sleep,
        stats: TimingStats | None = None,
        warm: Callable[[], object] | None = None,
        idle: IdleWindow | None = None,
        cpu_clock: Callable[[], float] = time.thread_time,
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"period must be positive, got {period_s}")
        if spin_s < 0:
            raise ValueError(f"spin time must not be negative, got {spin_s}")
        self.period_s = float(period_s)
        self.spin_s = float(spin_s)
        self._clock = clock
        self._sleep = sleep
        self.start = float(clock() if start is None else start)
        self.tick = 0
        self.missed = 0
        self.stats = stats if stats is not None else TimingStats()
        #: lateness of the last wake-up, seconds
        self.last_lateness = 0.0
        self.warm = warm
        #: opened while the pacer sleeps, for the background threads (see :class:`IdleWindow`)
        self.idle = idle
        #: duration of the last first (cold) and later (warm) ``warm`` call of a wait, seconds
        self.warm_first_cost = 0.0
        self.warm_cost = 0.0
        #: ``warm`` calls made, and those that ended more than 20 µs after the deadline
        self.warm_calls = 0
        self.warm_overruns = 0
        #: the periods skipped, each time: :func:`stall_record` (the first MAX_STALLS)
        self.stalls: list[dict] = []
        self.last_stall: dict | None = None
        self._cpu_clock = cpu_clock
        self._wall_mark = self.start
        self._cpu_mark = cpu_clock()

    def deadline(self, tick: int) -> float:
        """Clock time of grid point ``tick``."""
        return self.start + tick * self.period_s

    def wait(self) -> int:
        """Wait for the next deadline; return how many periods were skipped (0 normally)."""
        clock = self._clock
        target = self.tick + 1
        deadline = self.start + target * self.period_s
        now = clock()
        remaining = deadline - now
        if remaining > self.spin_s:
            idle = self.idle
            if idle is not None:
                idle.open(deadline - self.spin_s)
                self._sleep(remaining - self.spin_s)
                idle.close()
            else:
                self._sleep(remaining - self.spin_s)
            now = clock()
        warm = self.warm
        if warm is None:
            while now < deadline:
                now = clock()
        else:
            # The first call after the sleep runs cold and takes several times as long as the
            # next ones: each kind is expected to take what it took the last time. A call that
            # once took long (a burst of frames drained) must not stop the warm-up for good:
            # expect at most a third of the spin.
            cost = min(self.warm_first_cost, self.spin_s / 3)
            first = True
            while now < deadline:
                if deadline - now > 2.0 * cost + 20e-6:
                    warm()
                    t = clock()
                    cost = t - now
                    if first:
                        self.warm_first_cost = cost
                        first = False
                    else:
                        self.warm_cost = cost
                    self.warm_calls += 1
                    now = t
                    if now > deadline + 20e-6:
                        self.warm_overruns += 1  # this call made the wake-up late
                    cost = min(self.warm_cost, self.spin_s / 3)
                else:
                    now = clock()
        late = now - deadline
        skipped = 0
        if late >= self.period_s:
            # Latest grid point at or before now; at least target because late >= 0.
            latest = int((now - self.start) // self.period_s)
            skipped = max(0, latest - target)
        self.tick = target + skipped
        self.missed += skipped
        self.last_lateness = late
        self.stats.add(late)
        cpu = self._cpu_clock()
        if skipped:
            self.last_stall = stall_record(now, now - self._wall_mark, cpu - self._cpu_mark, skipped)
            if len(self.stalls) < MAX_STALLS:
                self.stalls.append(self.last_stall)
        self._wall_mark, self._cpu_mark = now, cpu
        return skipped



def try_realtime_priority(priority: int = 10) -> bool:
    """Switch the calling process to SCHED_FIFO at ``priority`` if permitted.

    Returns True on success, False otherwise (not Linux, not permitted, bad priority); never
    raises. CPU affinity is deliberately left alone: on a 2-core machine pinning the plant and the
    firmware would only make them compete for a core. The kernel's RT throttling
    (``sched_rt_runtime_us``) still keeps a runaway real-time loop from freezing the machine.
    """
    try:
        lo = os.sched_get_priority_min(os.SCHED_FIFO)
        hi = os.sched_get_priority_max(os.SCHED_FIFO)
        prio = min(max(int(priority), lo), hi)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        return os.sched_getscheduler(0) == os.SCHED_FIFO
    except (AttributeError, OSError, ValueError, TypeError):
        return False


def reset_normal_priority() -> bool:
    """Return the calling process to SCHED_OTHER; True on success, never raises."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return True
    except (AttributeError, OSError, ValueError, TypeError):
        return False


def background_threads_idle(loop_tid: int) -> int:
    """Put every thread of this process but ``loop_tid`` under SCHED_IDLE (Linux); never raises.

    A paced loop leaves its cores idle most of the time, and its background threads (the telemetry
    flusher, Rerun's encoder and file writer) get all of that idle time. Under SCHED_IDLE they run
    only when a core has nothing else to do: when the loop thread wakes it takes the core at once,
    instead of waiting for a background thread's time slice to end. Cheap enough (a system call
    per thread) to call again for threads started since. Returns how many threads it changed.
    """
    if not hasattr(os, "SCHED_IDLE"):
        return 0
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return 0
    changed = 0
    for tid in tids:
        if tid == loop_tid:
            continue
        try:
            if os.sched_getscheduler(tid) != os.SCHED_IDLE:
                os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
                changed += 1
        except OSError:  # the thread has ended, or not permitted
            pass
    return changed
