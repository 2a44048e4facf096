"""The plant emulator node: the servo's physics behind a CAN interface.

Every plant step (800 Hz by default) it publishes the sensor frame of the current state, takes the
newest valid valve command and integrates one RK4 step with it held.

Real time (the default): steps are paced on the wall clock on a grid shared with the controller
(``epoch``). At each control boundary (every second step at 800/400 Hz) the plant waits, for at most
``command_wait_s``, for the command computed from the sensor frame it has just sent (the command
echoes that frame's alive counter); one that does not arrive in time is a **deadline miss** and the
previous command is held. The default wait is the plant period less ``INTEGRATE_BUDGET_S``: the
command must be in while there is still time to integrate the step it drives and publish the next
sample on time (1.1 ms of the 1.25 ms step at 800 Hz). Sensor-to-command latency is measured from
the send of the sensor frame to the arrival of the command that echoes it. Arrival is the frame's
receive timestamp (:meth:`BusPort.arrival`), not the moment this process got round to it: a
command that was in the socket in time while the host held the plant up is on time (counted in
``late_pickups``; the plant's own lateness shows in its period jitter), and one that came after the
deadline is a miss even if the plant's wait overran and took it. A step between control
boundaries that starts more than half a step late sends no sample (``withheld_samples``): it would
reach the controller near the next period's start and be answered in place of that period's
sample. When the host stalls
the pacer skips the missed steps; the physics still integrates them, with the held voltage, so the
plant stays on real time.

Lockstep (``lockstep=True``): sensor frames only at control boundaries, and the plant waits, by
counter, for the command of that step before it integrates. Deterministic; a missing reply is a
NodeFailure after ``reply_timeout_s``.

Watchdog: no valid command for ``watchdog_periods`` control periods drives the valve to 0 V and the
node to FailSafe with CommandTimeoutFault set; a valid command brings it back to Running. A host
stall alone never trips it: at least half of that silence must be steps the plant ran (the whole host
stalls, so the controller could not answer during the skipped steps either; the voltage is held
through them). Without stalls it trips exactly ``watchdog_periods`` control periods after the last
command.
"""

from __future__ import annotations

import copy
import logging
import time
from dataclasses import dataclass

import numpy as np

from firmware_sim.app import BOOTING, FAILSAFE, RUNNING, STOPPED

from ..bus.codec import Codec
from ..errors import NodeFailure
from ..plant.model import Plant, PlantState
from ..record import rows_to_columns
from ..scenario import Scenario
from ..telemetry.ab import STALL, ab_counter
from ..telemetry.blueprint import PLANT, PLANT_SIGNALS
from ..timing import Pacer, TimingStats
from .pacing import pacer_summary, start_pacer
from .port import BusPort, CycleTimer, RateMeter

LOG = logging.getLogger(__name__)


# Real time: what a control-boundary step keeps, after its command came, to integrate and to
# publish the next sample on time (the work takes about 0.1 ms warm).
INTEGRATE_BUDGET_S = 0.15e-3
MAX_MISS_DETAILS = 10_000

# Why a control period missed its deadline (``deadline_miss_details``):
MISS_STALL = STALL  # the host stalled through the step: no sample went out
MISS_LATE = "late"  # the command for the sample came, after the deadline
MISS_OLDER = "older"  # a command came, but computed from an older sample
MISS_NONE = "none"  # no command for the sample by the time the plant went on

# Columns of the plant's per-step record.
RECORD_COLUMNS = ("t", "x", "x_dot", "x_ddot", "u", "d", "p_s", "p_l", "fresh_command")


@dataclass(frozen=True)
class PlantNodeConfig:
    scenario: Scenario
    duration_s: float
    lockstep: bool = False
    epoch: float | None = None  # perf_counter time of step 0; None: start now
    watchdog_periods: int = 4  # control periods without a valid command before the valve is closed
    command_wait_s: float | None = None  # how long a control-boundary step waits; None: period - INTEGRATE_BUDGET_S
    reply_timeout_s: float = 2.0  # lockstep: a controller silent this long has failed
    busy_poll: bool = True  # spin briefly on the socket before sleeping in select while waiting for a reply
    start_wait_s: float = 10.0  # lockstep: how long to wait for the controller's first reply
    rehearse: bool = True  # real time: rehearse the step's hot path while the pacer spins
    spin_s: float = 0.6e-3  # real time: how long before a step the pacer stops sleeping


class PlantNode:
    def __init__(self, cfg: PlantNodeConfig, port: BusPort, telemetry, clock=time.perf_counter) -> None:
        s = cfg.scenario
        self.cfg = cfg
        self.port = port
        self.clock = clock
        self.tel = telemetry
        init = s.spec.initial
        self.plant = Plant(s.plant_params, s.supply_profile(), s.plant_dt,
                           PlantState(init.x_m, init.x_dot_m_s, init.load_pressure_pa))
        self.h = s.plant_dt
        self.ratio = s.steps_per_control
        self.n_steps = int(round(cfg.duration_s / self.h))
        self.command_wait_s = (cfg.command_wait_s if cfg.command_wait_s is not None
                               else max(self.h - INTEGRATE_BUDGET_S, 0.5 * self.h))
        codec = port.codec
        self.status_timer = CycleTimer(codec.cycle_time_s("PlantStatus"), self.h, cfg.lockstep)
        self.heartbeat_timer = CycleTimer(codec.cycle_time_s("PlantHeartbeat"), self.h, cfg.lockstep)
        choices = codec.message("PlantHeartbeat").get_signal_by_name("NodeState").choices
        self.state_value = {str(name): value for value, name in choices.items()}

        self.state = BOOTING
        self.u_command = 0.0  # newest valid command
        self.u_applied = 0.0
        self.last_command_step: int | None = None
        self.last_command_wall: float | None = None
        self.stalled_since_command = 0  # skipped (host stall) steps since the last command
        self.fresh = False
        self.sent_at = [0.0] * 16  # send time of the sensor frame with each alive counter
        self.sent_step = [-1] * 16
        self.deadline_misses = 0
        # [sim time, kind, latency of the missed sample's command (None: never came)], the first MAX_MISS_DETAILS
        self.miss_details: list[list] = []
        self._missed = (-1, None)  # alive counter of the newest sample that missed, and its detail
        self.misses_in_stalls = 0
        self.late_commands = 0  # misses whose command came after the deadline, before the step was integrated
        self.late_pickups = 0  # commands in by the deadline that the plant, held up, took in after it
        self.withheld_samples = 0  # mid-period steps more than half a step late: no sample sent
        self._cmd_echo = -1  # alive counter echoed by the newest command, and when it arrived
        self._cmd_arrival = 0.0
        self.watchdog_trips: list[dict] = []
        self.recoveries = 0
        self.state_changes: list[tuple[float, str]] = [(0.0, BOOTING)]
        self.latency = TimingStats()
        self.work = TimingStats()  # real time: busy time of a step, waiting for the command excluded
        self.step_time = TimingStats()  # lockstep: wall time of a control step, sample to sample
        self.pacer: Pacer | None = None
        self.background_threads = 0  # threads put under SCHED_IDLE when the real-time loop started
        self.controller_state = None
        self.rows: list[tuple] = []
        self.steps_done = 0
        self.rate = RateMeter(port, codec.bitrate)
        self._phys = telemetry.group(PLANT, PLANT_SIGNALS[:7])
        self._timing = telemetry.group(PLANT, PLANT_SIGNALS[7:])
        self._latency_last = 0.0
        self.ab = ab_counter(telemetry)  # --rerun-ab: loop figures for windows with and without telemetry

    # ------------------------------------------------------------------ bus

    def _handle(self, decoded, step: int, now: float, expect: int | None) -> bool:
        """Take in one accepted frame; True if it is the command echoing ``expect``."""
        name, sig = decoded
        if name == "ValveCommand":
            echo = int(sig["SensorCounter"])
            self.u_command = sig["ValveVoltage"]
            self.last_command_step = step
            self.last_command_wall = now
            self.stalled_since_command = 0
            self.fresh = True
            arrival = self.port.arrival(now)
            self._cmd_echo, self._cmd_arrival = echo, arrival
            if self.sent_step[echo] >= 0:
                self._latency_last = arrival - self.sent_at[echo]
                self.latency.add(self._latency_last)
                if echo == self._missed[0]:  # the command of a sample that missed: how late it came
                    detail = self._missed[1]
                    if detail is not None and detail[2] is None:
                        detail[2] = self._latency_last
                    self._missed = (-1, None)
            return expect is None or echo == expect
        if name == "ControllerHeartbeat":
            self.controller_state = int(sig["NodeState"])
        return False

    def _wait_command(self, step: int, expect: int, deadline: float) -> bool:
        """Receive until the command echoing ``expect`` arrives or ``deadline``; True if it came."""
        clock = self.clock
        return self.port.wait_for(lambda d: self._handle(d, step, clock(), expect), deadline, self.cfg.busy_poll)

    def _take_command(self, step: int, counter: int, deadline: float) -> bool:
        """Real time, at a control boundary: wait for the command echoing ``counter`` until
        ``deadline`` and judge it by when it arrived; True if it was on time, else a deadline miss.

        A command that came after the deadline is taken in all the same (it is the newest one) and
        counted in ``late_commands``; one that was queued in time while this process was held up
        past the deadline is on time, counted in ``late_pickups``.
        """
        got = self._wait_command(step, counter, deadline)
        if not got:
            self._drain(step)  # held up past the deadline, the plant may find the command queued
        came = self.last_command_step == step
        if came and self._cmd_echo == counter and self._cmd_arrival <= deadline:
            if not got:
                self.late_pickups += 1
            return True
        if came and self._cmd_echo == counter:
            self._miss(step, MISS_LATE, self._latency_last)
        else:
            detail = self._miss(step, MISS_OLDER if came else MISS_NONE)
            self._missed = (counter, detail)  # filled in if its command still comes
        if self.fresh:
            self.late_commands += 1
        return False

    def _drain(self, step: int) -> None:
        """Take in everything already received, without waiting."""
        clock = self.clock
        self.port.drain(lambda d: self._handle(d, step, clock(), None))

    def _rehearsal(self):
        """What the pacer runs while it spins before a step (see :class:`~hil.timing.Pacer`).

        A call takes in one frame already queued, for real; when none is queued it runs the step's
        hot path on scratch copies: the sensor frame's encoding, a command through a scratch
        controller codec and this node's decoding, and one RK4 step of a copy of the plant.
        Nothing is sent. Each call does one bounded piece, so the pacer can tell whether the next
        fits.
        """
        db = self.port.codec.db
        own_side, controller_side = Codec("Plant", db=db), Codec("Controller", db=db)

        def rehearse() -> None:
            clock = self.clock
            step = self.steps_done
            # A queued frame is real work: one a call, so that each call's cost stays predictable.
            if self.port.drain(lambda d: self._handle(d, step, clock(), None), limit=1):
                return
            plant = copy.copy(self.plant)
            x, v, a = plant.sensors()
            own_side.encode("PlantSensors", {"Position": x, "Velocity": v, "Acceleration": a})
            frame = controller_side.encode("ValveCommand", {"ValveVoltage": self.u_command, "SensorCounter": 0})
            own_side.reset_sequence()
            if frame is not None:
                own_side.decode(frame)
            plant.advance(self.u_applied, 1)

        return rehearse

    def _sample_due(self, step: int, lateness: float) -> bool:
        """Real time: whether a step that starts ``lateness`` s after its grid time sends its sample.

        A control boundary always does (the controller waits for it). A step between boundaries
        more than half a step late does not: sent now, its sample would reach the controller near
        the next period's start and be answered in place of that period's sample.
        """
        return step % self.ratio == 0 or lateness <= 0.5 * self.h

    def _publish_sensors(self, step: int, now: float) -> int | None:
        x, v, a = self.plant.sensors()
        msg = self.port.send("PlantSensors", {"Position": x, "Velocity": v, "Acceleration": a})
        if msg is None:
            return None
        c = self.port.last_counter(msg)
        self.sent_at[c] = now
        self.sent_step[c] = step
        return c

    # ------------------------------------------------------------------ logic

    def _set_state(self, state: str, t: float) -> None:
        if state != self.state:
            self.state = state
            self.state_changes.append((t, state))
            self.tel.state(PLANT, int(round(t * 1e9)), state)

    def _miss(self, step: int, kind: str, latency: float | None = None) -> list | None:
        """Count a deadline miss of the control period at ``step``; returns its detail record."""
        t = step * self.h
        self.deadline_misses += 1
        self.misses_in_stalls += kind == MISS_STALL
        if self.ab is not None:
            self.ab.missed(t, kind)
        if len(self.miss_details) < MAX_MISS_DETAILS:
            detail = [t, kind, latency]
            self.miss_details.append(detail)
            return detail
        return None

    def _watchdog(self, step: int, t: float, now: float) -> None:
        """Choose the voltage to apply this step."""
        if self.last_command_step is None:
            self.u_applied = 0.0  # booting: valve closed until the first command
            return
        silent_steps = step - self.last_command_step
        window = self.cfg.watchdog_periods * self.ratio
        if silent_steps >= window and silent_steps - self.stalled_since_command >= max(1, window // 2):
            if self.state != FAILSAFE:
                self.watchdog_trips.append({
                    "t": t,
                    "since_last_command_sim_ms": 1e3 * silent_steps * self.h,
                    "since_last_command_wall_ms": 1e3 * (now - self.last_command_wall),
                    "stalled_ms": 1e3 * self.stalled_since_command * self.h,  # of that silence: host stalls
                })
                LOG.warning("plant: no valid command for %.1f ms: valve driven to 0 V (fail-safe)",
                            1e3 * silent_steps * self.h)
                self._set_state(FAILSAFE, t)
            self.u_applied = 0.0
            return
        if self.state != RUNNING:
            if self.state == FAILSAFE:
                self.recoveries += 1
                LOG.warning("plant: commands are back: leaving fail-safe")
            self._set_state(RUNNING, t)
        self.u_applied = self.u_command

    def _integrate(self, step: int, fresh: bool) -> tuple:
        """One RK4 step with the voltage the watchdog chose; returns the step's record row."""
        plant = self.plant
        t = step * self.h
        x, v, a = plant.sensors()
        ps = plant.supply(t)
        pl = plant.p_load
        u = self.u_applied
        plant.advance(u, 1)
        self.steps_done = step + 1
        return (t, x, v, a, u, plant.d_applied, ps, pl, 1.0 if fresh else 0.0)

    def _record(self, row: tuple) -> None:
        self.rows.append(row)
        self._phys.append(int(round(row[0] * 1e9)), row[1:8])  # x, x', x'', u, d, P_s, P_L

    def _periodic(self, step: int, now: float) -> None:
        if self.status_timer.due(step, now):
            plant = self.plant
            self.port.send("PlantStatus", {
                "AppliedVoltage": self.u_applied, "DeadZoneTrue": plant.d_applied,
                "SupplyPressure": plant.supply(step * self.h), "LoadPressure": plant.p_load})
            fps, load = self.rate.sample(now)
            jitter = self.pacer.last_lateness if self.pacer is not None else 0.0
            self._timing.append(int(round(step * self.h * 1e9)), (
                self._latency_last, jitter, float(self.deadline_misses), fps, load,
                float(self.port.codec.stats.rejected)))
        if self.heartbeat_timer.due(step, now):
            self._heartbeat()

    def _heartbeat(self) -> None:
        self.port.send("PlantHeartbeat", {
            "NodeState": self.state_value[self.state],
            "StaleSensorFault": 0,
            "CommandTimeoutFault": 1 if self.state == FAILSAFE else 0,
            "DeadlineMisses": min(self.deadline_misses, 0xFFFF),
            "RejectedFrames": min(self.port.codec.stats.rejected, 0xFFFF),
        })

    # ------------------------------------------------------------------ loops

    def run(self) -> None:
        self.tel.state(PLANT, 0, BOOTING)
        self.loop_start = self.clock()
        try:
            if self.cfg.lockstep:
                self._run_lockstep()
            else:
                self._run_realtime()
        finally:
            self.loop_wall_s = self.clock() - self.loop_start
            self._set_state(STOPPED, self.steps_done * self.h)
            self._heartbeat()

    def _run_realtime(self) -> None:
        cfg = self.cfg
        clock = self.clock
        start = cfg.epoch if cfg.epoch is not None else clock() + 0.05
        self.pacer, self.background_threads = start_pacer(  # step 0 at `start`
            self.h, start, cfg.spin_s, clock, self._rehearsal() if cfg.rehearse else None, self.tel)
        pacer = self.pacer
        ratio = self.ratio
        ab = self.ab
        step = 0
        while step < self.n_steps:
            skipped = pacer.wait()
            if skipped:
                # The host stalled: physics keeps real time with the held voltage; no frames for
                # the skipped steps (no burst), and their control boundaries count as misses.
                for _ in range(min(skipped, self.n_steps - step)):
                    if step % ratio == 0:
                        self._miss(step, MISS_STALL)
                        if ab is not None:
                            ab.period(step * self.h)
                    self.stalled_since_command += 1
                    self._watchdog(step, step * self.h, clock())
                    self._record(self._integrate(step, False))
                    step += 1
                if step >= self.n_steps:
                    break
            tick_start = clock()
            t = step * self.h
            if self._sample_due(step, pacer.last_lateness):
                counter = self._publish_sensors(step, tick_start)
            else:
                counter = None
                self.withheld_samples += 1
            waited = 0.0
            if ab is not None and step % ratio == 0:
                ab.period(t)
            if step % ratio == 0 and counter is not None:
                wait_start = clock()
                self._take_command(step, counter, tick_start + self.command_wait_s)
                waited = clock() - wait_start
            else:
                self._drain(step)
            now = clock()
            self._watchdog(step, t, now)
            self._record(self._integrate(step, self.fresh))
            self.fresh = False  # a command arriving from here on is new for the next step
            self._periodic(step, now)
            # The step's own work, without the wait for the command: what telemetry could slow down.
            work = clock() - tick_start - waited
            self.work.add(work)
            if ab is not None:
                ab.worked(t, work)
            step += 1

    def _run_lockstep(self) -> None:
        cfg = self.cfg
        clock = self.clock
        ratio = self.ratio
        step = 0
        self._await_controller(cfg.start_wait_s)
        self.loop_start = last_publish = clock()  # the loop proper: from the first sample
        counter = self._publish_sensors(step, last_publish)
        while step < self.n_steps:
            if counter is None:
                raise NodeFailure(f"plant: cannot send the sensor frame of step {step}")
            if not self._wait_command(step, counter, clock() + cfg.reply_timeout_s):
                k = step // ratio
                raise NodeFailure(
                    f"lockstep: no command for control step {k} (t = {k * self.h * ratio:.4f} s) within "
                    f"{cfg.reply_timeout_s:g} s: the controller is not answering on this bus")
            first = step
            done = []
            for _ in range(min(ratio, self.n_steps - step)):
                self._watchdog(step, step * self.h, clock())
                done.append(self._integrate(step, step == first))
                step += 1
            self.fresh = False
            # The next sample goes out before the bookkeeping: the controller works meanwhile.
            if step < self.n_steps:
                now = clock()
                counter = self._publish_sensors(step, now)
                self.step_time.add(now - last_publish)
                last_publish = now
            for j, row in enumerate(done, first):
                self._record(row)
                self._periodic(j, clock())

    def _await_controller(self, timeout: float) -> None:
        """Lockstep start: heartbeat (Booting) until the controller's heartbeat is heard.

        A lockstep sample is sent once; it must not go out before the controller listens, which
        two nodes started by hand, in either order, cannot otherwise know.
        """
        clock = self.clock

        def heard(decoded) -> bool:
            self._handle(decoded, 0, clock(), None)
            return decoded[0] == "ControllerHeartbeat"

        if not self.port.heartbeat_until(self._heartbeat, heard, timeout, self.heartbeat_timer.cycle_s):
            raise NodeFailure(f"lockstep: no controller heartbeat within {timeout:g} s: "
                              "the controller is not answering on this bus")

    # ------------------------------------------------------------------ results

    def _misses_by_kind(self) -> dict[str, int]:
        """All misses by kind; past MAX_MISS_DETAILS the ones not in a stall are ``unknown``."""
        kinds = {k: 0 for k in (MISS_STALL, MISS_LATE, MISS_OLDER, MISS_NONE)}
        for _, kind, _ in self.miss_details:
            kinds[kind] += 1
        kinds[MISS_STALL] = self.misses_in_stalls
        rest = self.deadline_misses - sum(kinds.values())
        if rest:
            kinds["unknown"] = rest
        return kinds

    def record(self) -> dict[str, np.ndarray]:
        return rows_to_columns(self.rows, RECORD_COLUMNS)

    def report(self) -> dict:
        pacer = self.pacer
        return {
            "node": "plant",
            "mode": "lockstep" if self.cfg.lockstep else "realtime",
            "steps": self.steps_done,
            "sim_time_s": self.steps_done * self.h,
            "loop_wall_s": getattr(self, "loop_wall_s", None),
            "state": self.state,
            "state_changes": self.state_changes,
            "deadline_misses": self.deadline_misses,
            "command_wait_s": self.command_wait_s,
            "deadline_misses_in_stalls": self.misses_in_stalls,
            "deadline_miss_times_s": [t for t, _, _ in self.miss_details],
            "deadline_miss_details": [{"t_s": t, "kind": kind, "latency_s": lat} for t, kind, lat in self.miss_details],
            "deadline_misses_by_kind": self._misses_by_kind(),
            "control_periods": (self.steps_done + self.ratio - 1) // self.ratio,
            "late_commands": self.late_commands,
            "late_pickups": self.late_pickups,
            "withheld_samples": self.withheld_samples,
            "latency_s": self.latency.summary(),
            "work_s": self.work.summary(),
            "lockstep_step_s": self.step_time.summary() if self.cfg.lockstep else None,
            "telemetry_ab": self.ab.summary() if self.ab is not None else None,
            **pacer_summary(pacer, self.background_threads),
            "skipped_steps": pacer.missed if pacer is not None else 0,
            "watchdog_trips": self.watchdog_trips,
            "watchdog_recoveries": self.recoveries,
            "controller_state": self.controller_state,
            "bus": self.port.summary(),
        }
