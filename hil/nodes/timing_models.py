"""The controller's two real-time timing models, as real firmware has them.

- ``sample``: synchronised to the bus. The law runs when every second sensor frame arrives (the
  DBC's control period over its sensor cycle), with the frame's receive timestamp as its reference
  time; the node sleeps until shortly before the next one is due and takes it the moment it comes.
  A period whose frame is ``trigger_timeout_s`` overdue runs with the held sample (a stale period),
  as firmware with a fallback timer does, so the valve still gets its command on time.
- ``timer``: a 400 Hz timer of its own, at whatever phase it started. Each period takes the
  newest valid sample if it arrived at most ``max_sample_age_s`` before the period began (default
  just over one sensor cycle), else it holds the last one and counts a stale period.

Neither knows the plant's grid. Both skip and count the periods of a host stall, never bursting
through them. A mixin of :class:`~hil.nodes.controller.ControllerNode`, which gives the state, the
bus handling and the control period (:meth:`_control`).
"""

from __future__ import annotations

import os
import time

from ..timing import stall_record
from .base import START_LEAD_S
from .port import EMPTY

TRIGGERS = ("sample", "timer")
TIMER_SPIN_S = 0.6e-3
SAMPLE_SPIN_S = 0.3e-3


class TimingModels:
    def _skipped(self, n: int, t_ref: float, stall: dict) -> None:
        """``n`` periods skipped in a stall that ended at reference time ``t_ref``; ``stall`` says
        whether the loop itself ran through it (:func:`hil.timing.stall_record`)."""
        if n > 0:
            self.skipped_periods += n
            if len(self.skips) < 10_000:
                self.skips.append((t_ref, n, stall["own"]))
    def _period(self, t_ref: float, sample: tuple | None, woke: float, next_due: float) -> None:
        """One real-time period from its wake-up: the law, its work, an overrun past ``next_due``."""
        self._control(t_ref, sample, woke)
        work = self.clock() - woke
        self.work.add(work)
        observer = self.observer
        if observer is not None:
            observer.period(t_ref)
            observer.worked(t_ref, work)
        if self.clock() > next_due:
            self.overruns += 1
    def _run_realtime(self) -> None:
        if self.cfg.trigger == "timer":
            self._run_timer()
        else:
            self._run_sample_triggered()

    def _run_timer(self) -> None:
        cfg, clock, T = self.cfg, self.clock, self.T
        start = cfg.start_at if cfg.start_at is not None else clock() + START_LEAD_S
        pacer = self._start_pacer(T, start, self._rehearsal(drain=True) if cfg.rehearse else None)
        give_up = start + cfg.start_wait_s
        tick0 = None
        while True:
            skipped = pacer.wait()
            woke = clock()
            period = pacer.deadline(pacer.tick)
            self._drain()
            sample = self._young_sample(period)
            if tick0 is None:
                if sample is None:
                    self._booting(give_up)
                    if pacer.tick % self.heartbeat_timer.every == 0:
                        self._heartbeat()
                    continue
                tick0, self.origin = pacer.tick, period
            elif skipped:
                self._skipped(skipped, (pacer.tick - tick0) * T, pacer.last_stall)
            t_ref = (pacer.tick - tick0) * T
            if self._done(t_ref):
                break
            self._period(t_ref, sample, woke, pacer.deadline(pacer.tick + 1))

    def _run_sample_triggered(self) -> None:
        cfg, clock, T = self.cfg, self.clock, self.T
        self._start_realtime()
        warm = self._rehearsal(drain=False) if cfg.rehearse else None
        give_up = clock() + cfg.start_wait_s
        timeout = cfg.trigger_timeout_s
        expected = None  # when the next trigger frame is due
        last_mark = (clock(), time.thread_time())  # wall and own CPU time at the last wake-up
        while True:
            if expected is None:
                got = self.port.heartbeat_until(self._heartbeat, self._handle, give_up - clock(),
                                                self.heartbeat_timer.cycle_s)
                if not got:
                    self._booting(give_up)
            else:
                got = self._wait_trigger(expected, expected + timeout, warm)
            woke = clock()
            mark, last_mark = last_mark, (woke, time.thread_time())
            if got:
                self._drain()  # frames queued behind the trigger (a held-up node): use the newest
            young = self._young_sample(woke)
            if got and young is not None:
                arrival = young[2]
                if self.origin is None:
                    self.origin = arrival
                elif arrival > expected + T:
                    self._skipped(int((arrival - expected) // T), arrival - self.origin, self._stall(mark, woke))
                t_ref = arrival - self.origin
                sample = young
                expected = arrival + T
            elif expected is not None and woke >= expected + timeout:
                # no trigger in time: the period runs with the newest sample if it is young, else holds
                missed = int((woke - expected - timeout) // T)
                self._skipped(missed, woke - self.origin, self._stall(mark, woke))
                expected += missed * T
                t_ref = expected - self.origin
                sample = young
                expected += T
            else:
                continue  # an old frame: wait for the next
            if self._done(t_ref):
                break
            self._period(t_ref, sample, woke, expected)

    @staticmethod
    def _stall(mark: tuple[float, float], woke: float) -> dict:
        return stall_record(woke, woke - mark[0], time.thread_time() - mark[1], 1)

    def _wait_trigger(self, expected: float, deadline: float, warm) -> bool:
        """Receive until a trigger frame or ``deadline``: asleep in select (an idle window for
        the telemetry flusher) until shortly before the frame is ``expected``, then spinning on
        the socket, rehearsing while there is time, so that the frame is taken the moment it comes."""
        port, clock, idle = self.port, self.clock, self.idle
        spin_from = expected - self.spin_s
        cost = 0.0
        while True:
            now = clock()
            if now >= deadline:
                return False
            if now < spin_from:
                idle.open(spin_from)
                decoded = port.poll(min(spin_from, deadline) - now)
                idle.close()
            else:
                decoded = port.poll(0.0)
                if decoded is EMPTY:
                    # The frame's sender may be waiting for this very CPU (a woken task does not
                    # preempt a spinning one at once): yield it, or the plant stays held until
                    # this wait gives up (docs/benchmarks.md).
                    os.sched_yield()
                if decoded is EMPTY and warm is not None and expected - now > 2.0 * cost + 20e-6:
                    warm()
                    cost = min(clock() - now, self.spin_s / 3)
                    continue
            if decoded and self._handle(decoded):
                return True
