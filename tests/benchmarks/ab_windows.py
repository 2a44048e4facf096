"""Telemetry on and off in alternate windows of one run: what telemetry costs a loop.

The host's speed drifts by tens of percent from one minute to the next, more than telemetry
costs, so a run with telemetry beside a run without compares the minutes as much as the settings.
This module is a loop observer (:mod:`hil.nodes.observer`): with

    HIL_LOOP_OBSERVER=ab_windows:observer HIL_AB_PERIOD_S=S  (and this folder on PYTHONPATH)

each node logs its signal groups only in the even windows of ``S`` seconds of sim time (``[0, S)``,
``[2S, 3S)``, ...) and appends nothing in the odd ones. Its real-time loop counts work per step,
control periods and deadline misses apart for the two kinds of window (:class:`ABCounter`), and
its summary gives both under ``observer``. Sim time is shared, so both nodes switch together.
Without ``HIL_AB_PERIOD_S`` the observer only adds the CPU of each thread to the summary.

The first ``settle_s`` of each window is not counted: the flusher drains every ``period`` (0.5 s),
so the rows of an on window are still sent early in the off window after it.

What an off window still has, that a whole run with ``--rerun off`` would not: the Telemetry
object and Rerun's threads, idle, and the flusher waking every period to find nothing (it then
skips its flush). Node state changes are logged in both kinds of window (they are rare).
Not product code: tests/benchmarks only.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

from hil.errors import HilError
from hil.nodes.observer import LoopObserver
from hil.timing import TimingStats

PERIOD_ENV = "HIL_AB_PERIOD_S"
# How long after a switch the flusher may still be sending the window before: its period plus
# the time one flush takes (tens of ms).
SETTLE_MARGIN_S = 0.25
STALL = "stall"  # the kind of miss a host stall makes (hil.nodes.plant.MISS_STALL)


class ABWindows:
    """Which sim times log (even windows) and which are counted (all but each window's start)."""

    __slots__ = ("period_s", "settle_s", "period_ns", "settle_ns")

    def __init__(self, period_s: float, settle_s: float) -> None:
        if not period_s >= 2 * settle_s:
            raise HilError(f"HIL_AB_PERIOD_S: windows of {period_s:g} s are too short; at least {2 * settle_s:g} s "
                           f"(the first {settle_s:g} s of each are not counted: the flusher is still sending "
                           "the window before)")
        self.period_s = period_s
        self.settle_s = settle_s
        self.period_ns = int(round(period_s * 1e9))
        self.settle_ns = int(round(settle_s * 1e9))

    @classmethod
    def for_flush_period(cls, period_s: float, flush_period_s: float) -> ABWindows:
        return cls(period_s, flush_period_s + SETTLE_MARGIN_S)

    def logging(self, sim_time_ns: int) -> bool:
        """Whether telemetry logs at this sim time."""
        return not (sim_time_ns // self.period_ns) & 1

    def counted_window(self, sim_time_ns: int) -> int | None:
        """The index of the window this sim time is counted in (even: on), None while settling."""
        k, r = divmod(sim_time_ns, self.period_ns)
        return None if r < self.settle_ns else k

    def phase(self, sim_time_ns: int) -> bool | None:
        """True in a counted part of an on window, False of an off window, None while settling."""
        k = self.counted_window(sim_time_ns)
        return None if k is None else not k & 1

    def describe(self) -> dict:
        return {"period_s": self.period_s, "settle_s": self.settle_s}


class _Side:
    __slots__ = ("work", "steps", "periods", "misses", "misses_by_kind")

    def __init__(self) -> None:
        self.work = TimingStats()
        self.steps = 0  # steps whose work was counted
        self.periods = 0  # control periods (boundaries) counted
        self.misses = 0
        self.misses_by_kind: dict[str, int] = {}

    def summary(self) -> dict:
        return {"work_s": self.work.summary(), "steps": self.steps, "control_periods": self.periods,
                "deadline_misses": self.misses, "deadline_misses_in_stalls": self.misses_by_kind.get(STALL, 0),
                "deadline_misses_by_kind": dict(self.misses_by_kind)}


class ABCounter(LoopObserver):
    """A node's loop figures, counted apart for on and off windows (settling parts left out).

    Besides the two sides' distributions it keeps each window's mean work (two numbers a window),
    so that a window can be set against its neighbours: the host's speed drifts over seconds too.
    """

    __slots__ = ("windows", "_sides", "_window_work")

    def __init__(self, windows: ABWindows) -> None:
        self.windows = windows
        self._sides = {True: _Side(), False: _Side()}
        self._window_work: dict[int, list] = {}  # window index -> [total work, steps]

    def _side(self, sim_time_s: float) -> _Side | None:
        phase = self.windows.phase(int(round(sim_time_s * 1e9)))
        return None if phase is None else self._sides[phase]

    def period(self, sim_time_s: float) -> None:
        """A control period started at this sim time (its deadline could be missed)."""
        side = self._side(sim_time_s)
        if side is not None:
            side.periods += 1

    def worked(self, sim_time_s: float, work_s: float) -> None:
        """The busy time of the loop step at this sim time."""
        k = self.windows.counted_window(int(round(sim_time_s * 1e9)))
        if k is None:
            return
        side = self._sides[not k & 1]
        side.steps += 1
        side.work.add(work_s)
        acc = self._window_work.get(k)
        if acc is None:
            self._window_work[k] = [work_s, 1]
        else:
            acc[0] += work_s
            acc[1] += 1

    def missed(self, sim_time_s: float, kind: str) -> None:
        """The control period at this sim time missed its deadline; ``kind`` says why (see
        :mod:`hil.nodes.plant`; ``stall``, a host stall, is also counted apart)."""
        side = self._side(sim_time_s)
        if side is not None:
            side.misses += 1
            side.misses_by_kind[kind] = side.misses_by_kind.get(kind, 0) + 1

    def finish(self) -> dict:
        return {"telemetry_ab": self.summary(), "threads_cpu_s": thread_cpu_s()}

    def summary(self) -> dict:
        """Both sides, and ``windows``: ``[index, steps, mean work]`` of each window (even: on)."""
        return {**self.windows.describe(), "on": self._sides[True].summary(), "off": self._sides[False].summary(),
                "windows": [[k, n, total / n] for k, (total, n) in sorted(self._window_work.items())]}


def neighbour_ratios(windows: list[list]) -> list[float]:
    """Each off window's mean work against the mean of the on windows next to it, as on / off - 1.

    A window's neighbours ran seconds before and after it, so a drift of the host's speed over
    the run mostly cancels; windows with no counted step on either side are left out.
    """
    mean = {int(k): m for k, n, m in windows if n}
    out = []
    for k, m in mean.items():
        if k & 1 and m > 0:
            around = [mean[j] for j in (k - 1, k + 1) if j in mean]
            if around:
                out.append(sum(around) / len(around) / m - 1)
    return out


def thread_cpu_s() -> dict[str, float]:
    """CPU seconds of each thread of this process, by name (Linux; empty elsewhere).

    The main thread is ``loop``; Python threads go by their ``threading`` name (the telemetry
    flusher is ``hil-telemetry-<node>``), native ones (Rerun's) by their kernel name. Threads of
    one name are summed. Threads that have already ended are not listed.
    """
    task = Path("/proc/self/task")
    if not task.is_dir():
        return {}
    names = {t.native_id: t.name for t in threading.enumerate()}
    names[threading.main_thread().native_id] = "loop"
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for d in task.iterdir():
        try:
            stat = (d / "stat").read_text()
            comm = (d / "comm").read_text().strip()
        except OSError:  # the thread ended meanwhile
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) "; utime and stime are fields 14, 15
        name = names.get(int(d.name), comm)
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


class ThreadCpu(LoopObserver):
    """Only the CPU of each thread, taken when the loop ends (the telemetry threads still run)."""

    def finish(self) -> dict:
        return {"threads_cpu_s": thread_cpu_s()}


def observer(kind: str, node, telemetry) -> LoopObserver:
    """The factory ``HIL_LOOP_OBSERVER`` names: windows of ``HIL_AB_PERIOD_S``, or thread CPU only."""
    text = os.environ.get(PERIOD_ENV, "").strip()
    if not text:
        return ThreadCpu()
    try:
        period_s = float(text)
    except ValueError:
        raise HilError(f"{PERIOD_ENV}={text}: not a number of seconds") from None
    if node.cfg.lockstep:
        raise HilError(f"{PERIOD_ENV} measures the real-time loop; a lockstep run has no deadlines to compare")
    if not telemetry.enabled:
        raise HilError(f"{PERIOD_ENV} compares the loop with and without telemetry: it needs a sink, not --rerun off")
    windows = ABWindows.for_flush_period(period_s, telemetry.period)
    for grp in telemetry.groups:
        grp.keep_only(windows.logging)
    return ABCounter(windows)
