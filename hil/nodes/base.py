"""What every CAN node of a HIL run has: state, heartbeat and status timers, run and stop, summary.

A node subclasses :class:`NodeBase` and gives its loops (``_run_realtime``, ``_run_lockstep``),
its state, its sim time and its own part of the heartbeat and the summary. The real-time setup
both nodes share is here too: a pacer that rehearses the hot path while it spins, and telemetry
that works in the pacer's idle windows while every other thread runs under SCHED_IDLE.
"""

from __future__ import annotations

from collections.abc import Callable

from firmware_sim.app import NodeState

from ..timing import IdleWindow, Pacer, TimingStats, background_threads_idle
from .observer import LoopObserver
from .port import BusPort, CycleTimer, RateMeter

START_LEAD_S = 0.05  # a node told to start "now" starts its clock this long after, to be ready


class NodeBase:
    KIND = ""  # "plant" or "controller": the telemetry node and the summary's "node"

    def __init__(self, cfg, port: BusPort, telemetry, clock: Callable[[], float], step_s: float) -> None:
        self.cfg = cfg
        self.port = port
        self.clock = clock
        self.tel = telemetry
        codec = port.codec
        self._heartbeat_name = f"{codec.node}Heartbeat"
        self.status_timer = CycleTimer(codec.cycle_time_s(f"{codec.node}Status"), step_s, cfg.lockstep)
        self.heartbeat_timer = CycleTimer(codec.cycle_time_s(self._heartbeat_name), step_s, cfg.lockstep)
        self.state_changes: list[tuple[float, str]] = [(0.0, NodeState.Booting.name)]  # (time, state name)
        self._reported_state = NodeState.Booting
        self.rate = RateMeter(port, codec.bitrate)
        self.observer: LoopObserver | None = None  # a measurement tool's hook (hil.nodes.observer)
        self.work = TimingStats()  # real time: busy time of a loop step, waiting excluded
        self.pacer: Pacer | None = None
        self.idle: IdleWindow | None = None
        self.background_threads = 0  # threads put under SCHED_IDLE when the real-time loop started
        self.loop_wall_s: float | None = None
        self.spin_s = cfg.spin_s

    # -- what a node gives ----------------------------------------------------------------------

    state: NodeState
    sim_time: float  # the node's time of the step it is at

    def _heartbeat_signals(self) -> dict:
        raise NotImplementedError

    def _summary(self) -> dict:
        raise NotImplementedError

    def _finish(self) -> None:
        """After the loop, before the node reports Stopped."""

    # -- shared ---------------------------------------------------------------------------------

    def _note_state(self, t: float) -> None:
        """Record and log a change of :attr:`state` at node time ``t``."""
        if self.state != self._reported_state:
            self._reported_state = self.state
            self.state_changes.append((t, self.state.name))
            self.tel.state(self.KIND, int(round(t * 1e9)), self.state.name)

    def _heartbeat(self) -> None:
        self.port.send(self._heartbeat_name, {"NodeState": int(self.state), **self._heartbeat_signals()})

    def run(self) -> None:
        self.tel.state(self.KIND, 0, NodeState.Booting.name)
        start = self.clock()
        try:
            if self.cfg.lockstep:
                self._run_lockstep()
            else:
                self._run_realtime()
        finally:
            self.loop_wall_s = self.clock() - start
            self._finish()
            self.state = NodeState.Stopped
            self._note_state(self.sim_time)
            self._heartbeat()

    def _start_realtime(self) -> None:
        """Telemetry works in the loop's idle windows; every other thread runs under SCHED_IDLE."""
        self.idle = IdleWindow(self.clock)
        self.tel.pace_with(self.idle)
        self.background_threads = background_threads_idle(self.idle.loop_tid)

    def _start_pacer(self, period_s: float, first_at: float, rehearse: Callable[[], object] | None) -> Pacer:
        """:meth:`_start_realtime`, and a :class:`Pacer` whose first wait returns at ``first_at``;
        ``rehearse`` runs while it spins, and the pacer opens the idle windows while it sleeps."""
        self._start_realtime()
        # the first wait returns at grid point 1: the grid starts one period early
        self.pacer = Pacer(period_s, spin_s=self.spin_s, start=first_at - period_s, clock=self.clock,
                           warm=rehearse, idle=self.idle)
        return self.pacer

    def summary(self) -> dict:
        pacer = self.pacer
        return {
            "node": self.KIND,
            "mode": "lockstep" if self.cfg.lockstep else "realtime",
            "state": self.state.name,
            "state_changes": self.state_changes,
            "loop_wall_s": self.loop_wall_s,
            "work_s": self.work.summary(),
            "jitter_s": pacer.stats.summary() if pacer is not None else None,
            "rehearsals": pacer.warm_calls if pacer is not None else 0,
            "rehearsal_overruns": pacer.warm_overruns if pacer is not None else 0,
            "background_threads_idle": self.background_threads,
            **self._summary(),
            "bus": self.port.summary(),
        }
