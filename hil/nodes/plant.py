"""The plant emulator node: the servo's physics behind a CAN interface.

Real time (the default): the plant runs free on its own clock and never waits for the controller.
At each step instant (800 Hz by default) it takes in the frames that have arrived, integrates the
step that just ended with the commands that arrived in it, each from its receive timestamp (the
RK4 step split there, :class:`~hil.plant.timed.TimedValve`), and publishes the sensor frame of the
new state. The newest valid command wins, whichever sample it answers. When the host stalls, the
pacer skips the missed instants: no frames for them (no burst), and the physics integrates them,
with every command that arrived meanwhile at its own time, so the plant stays on real time.

Lockstep (``lockstep=True``): a sensor frame at each control boundary, and the plant waits, by
counter, for the command answering it; the command takes effect ``latency_s`` after its sample
(a model of transport and compute delay; 0 reproduces ``hil simulate``). Deterministic; a missing
reply is a NodeFailure after ``reply_timeout_s``.

What the plant measures of the commands (deadline misses, latency, intervals) is in
:mod:`.command_timing`, the watchdog in :mod:`.watchdog`.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from firmware_sim.app import NodeState

from ..bus.codec import Codec
from ..bus.quantities import COMMAND, SENSORS, command_answers, command_signals, command_voltage, sensor_signals
from ..errors import NodeFailure
from ..plant.model import Plant, PlantState
from ..plant.timed import TimedValve
from ..record import RowLog
from ..scenario import Scenario
from ..telemetry.blueprint import ORIGIN_SIGNAL, PLANT, PLANT_PHYSICS, PLANT_SAMPLE_SIGNALS, PLANT_TIMING
from ..timing import TimingStats
from .base import START_LEAD_S, NodeBase
from .command_timing import CommandTiming
from .port import BusPort
from .watchdog import CommandWatchdog

LOG = logging.getLogger(__name__)

# Columns of the plant's step log. Row j: the state at the step's start t (the sample of
# that instant, with its alive counter and the clock time it was sent, if one was), and the
# voltage in force at the step's end with its true d(u); ``commands`` took effect in the step.
STEP_LOG_COLUMNS = ("t", "x", "x_dot", "x_ddot", "u", "d", "p_s", "p_l", "commands", "sample_counter", "sample_sent")
# The columns the physics telemetry group (PLANT_PHYSICS, in its order) logs of each row.
PHYSICS_COLUMNS = ("x", "x_dot", "x_ddot", "u", "d", "p_s", "p_l")
_PHYSICS = slice(STEP_LOG_COLUMNS.index(PHYSICS_COLUMNS[0]), STEP_LOG_COLUMNS.index(PHYSICS_COLUMNS[-1]) + 1)
assert STEP_LOG_COLUMNS[_PHYSICS] == PHYSICS_COLUMNS and len(PHYSICS_COLUMNS) == len(PLANT_PHYSICS)
# One row per command received: when it took effect, its voltage, the sample it answers.
COMMAND_COLUMNS = ("command_t", "command_u", "command_t_sample", "command_echo")


@dataclass(frozen=True)
class PlantNodeConfig:
    scenario: Scenario
    duration_s: float
    lockstep: bool = False
    start_at: float | None = None  # real time: clock time of sim time 0; None: shortly after the loop starts
    latency_s: float = 0.0  # lockstep: a command takes effect this long after its sample
    watchdog_periods: int = 4  # control periods without a valid command before the valve is closed
    miss_tolerance_s: float = 1e-3  # a command later than one control period plus this is a deadline miss
    latency_budget_s: float | None = None  # commands slower than this are counted; None: one control period
    reply_timeout_s: float = 2.0  # lockstep: a controller silent this long has failed
    busy_poll: bool = True  # lockstep: spin briefly on the socket before sleeping in select
    start_wait_s: float = 10.0  # lockstep: how long to wait for the controller's first heartbeat
    rehearse: bool = True  # real time: rehearse the step's hot path while the pacer spins
    spin_s: float = 0.6e-3  # real time: how long before a step the pacer stops sleeping


class PlantNode(NodeBase):
    KIND = PLANT

    def __init__(self, cfg: PlantNodeConfig, port: BusPort, telemetry, clock=time.perf_counter) -> None:
        s = cfg.scenario
        super().__init__(cfg, port, telemetry, clock, s.plant_dt)
        init = s.spec.initial
        self.plant = Plant(s.plant_params, s.supply_profile(), s.plant_dt,
                           PlantState(init.x_m, init.x_dot_m_s, init.load_pressure_pa))
        self.valve = TimedValve(self.plant)
        # the sensors' view of the plant (hil.plant.sensors): None when ideal. Their lag runs at
        # every plant step, published or not, so the frames carry what `hil simulate` reads.
        model = s.sensor_model()
        self._sensors = model.reader(s.plant_dt) if model is not None else None
        self._reading = self._sensors.read(0, self.plant.sensors()) if self._sensors is not None else None
        self.h = s.plant_dt
        self.T = s.control_dt
        self.ratio = s.steps_per_control
        self.n_steps = int(round(cfg.duration_s / self.h))
        budget = cfg.latency_budget_s if cfg.latency_budget_s is not None else self.T
        self.timing = CommandTiming(self.T, cfg.miss_tolerance_s, budget,
                                    on_miss=self._missed)
        self.watchdog = CommandWatchdog(cfg.watchdog_periods * self.T, self.h)
        self.state = NodeState.Booting
        self.origin: float | None = None  # real time: clock time of sim time 0
        self.controller_state: NodeState | None = None  # from its heartbeat (the codec checked the range)
        self.rows = RowLog(STEP_LOG_COLUMNS)
        self.commands = RowLog(COMMAND_COLUMNS)
        self._arrived: list[tuple] = []  # commands scheduled, not yet accounted for
        self._sample = (-1.0, math.nan)  # counter and send time of the sample of the present instant
        self._echo = -1  # the counter the newest command echoed
        self.step_time = TimingStats()  # lockstep: wall time of a control step, sample to sample
        self.skipped_steps = 0
        self._phys = telemetry.group(PLANT, PLANT_PHYSICS)
        self._timing = telemetry.group(PLANT, PLANT_TIMING)
        self._samples = telemetry.group(PLANT, PLANT_SAMPLE_SIGNALS)
        self._origin = telemetry.group(PLANT, (ORIGIN_SIGNAL,))

    @property
    def sim_time(self) -> float:
        return self.plant.t

    # ------------------------------------------------------------------ bus

    def _handle(self, decoded) -> None:
        name, sig = decoded
        if name == COMMAND:
            echo = command_answers(sig)
            if self.cfg.lockstep:
                t_sample = self.timing.sample_time(echo)  # the newest sample of that counter
                t = self.plant.t if t_sample is None else t_sample + self.cfg.latency_s
            elif self.origin is not None:
                t = self.port.arrival() - self.origin
            else:  # before the loop began: at once
                t = self.plant.t
            u = command_voltage(sig)
            self._arrived.append((t, echo, self.valve.schedule(t, u), u))
            self._echo = echo
        elif name == "ControllerHeartbeat":
            self.controller_state = NodeState(int(sig["NodeState"]))

    def _account(self) -> None:
        """The bookkeeping of the commands that arrived (after the sample is out: it can wait)."""
        for t, echo, t_effect, u in self._arrived:
            t_sample = self.timing.command(t, echo)
            self.commands.append((t_effect, u, math.nan if t_sample is None else t_sample, float(echo)))
        self._arrived.clear()

    def _drain(self) -> None:
        """Take in everything already received, without waiting."""
        self.port.drain(self._handle)

    def status_text(self) -> str:
        """One line for the terminal (hil.nodes.status)."""
        t, lat = self.timing, self.timing.latency
        periods = max(1, t.control_periods)
        p50, p99 = lat.percentile(50), lat.percentile(99)
        return (f"plant {self.state.name:8s} t {self.plant.t:7.2f} s  latency p50/p99 {_us(p50)}/{_us(p99)} us  "
                f"misses {t.deadline_misses} ({100 * t.deadline_misses / periods:.2f} %)  "
                f"watchdog trips {len(self.watchdog.trips)}")

    def _publish_sensors(self) -> int | None:
        x, v, a = self.plant.sensors() if self._sensors is None else self._reading
        sent = self.clock()
        msg = self.port.send(SENSORS, sensor_signals(x, v, a))
        if msg is None:
            return None
        c = self.port.last_counter(msg)
        t = self.plant.t
        self.timing.sample_sent(c, t)
        self._sample = (float(c), sent)
        self._samples.append(int(round(t * 1e9)), self._sample)
        return c

    def _rehearsal(self):
        """What the pacer runs while it spins before a step (see :class:`~hil.timing.Pacer`).

        A call takes in one frame already queued, for real; when none is queued it runs the step's
        hot path on scratch copies: the sensor frame's encoding, a command through a scratch
        controller codec and this node's decoding, and a split RK4 step of a copy of the plant.
        Nothing is sent. Each call does one bounded piece, so the pacer can tell whether the next
        fits.
        """
        db = self.port.codec.db
        own_side, controller_side = Codec("Plant", db=db), Codec("Controller", db=db)
        def rehearse() -> None:
            if self.port.drain(self._handle, limit=1):
                return
            plant = copy.copy(self.plant)
            x, v, a = plant.sensors()
            own_side.encode(SENSORS, sensor_signals(x, v, a))
            u = self.valve.u
            frame = controller_side.encode(COMMAND, command_signals(u, 0))
            own_side.reset_sequence()
            if frame is not None:
                own_side.decode(frame)
            plant.advance_split([(u, 0.5 * self.h), (u, 0.5 * self.h)])

        return rehearse

    # ------------------------------------------------------------------ one step

    def _set_state(self, state: NodeState, t: float) -> None:
        self.state = state
        self._note_state(t)

    def _step(self, ran: bool) -> tuple:
        """Integrate the step from the present instant with the commands due in it; its record row."""
        plant, valve, wd = self.plant, self.valve, self.watchdog
        t0 = plant.t
        x, v, a = plant.sensors()
        ps, pl = plant.supply(t0), plant.p_load
        close = wd.close_at(t0, t0 + self.h, valve.next_time())
        applied = valve.step(close)
        wd.stepped(ran)
        if close is not None and (not applied or close < applied[0][0]):
            wd.trip(max(close, t0))
            LOG.warning("plant: no valid command for %.1f ms: valve driven to 0 V (fail-safe)",
                        wd.trips[-1]["since_last_command_ms"])
            self._set_state(NodeState.FailSafe, max(close, t0))
        for te, _ in applied:
            if wd.commanded(te):
                LOG.warning("plant: commands are back: leaving fail-safe")
            if self.state != NodeState.Running:
                self._set_state(NodeState.Running, te)
        if self._sensors is not None:
            self._reading = self._sensors.read(plant.steps, plant.sensors())
        counter, sent = self._sample
        self._sample = (-1.0, math.nan)
        if self.observer is not None and (plant.steps - 1) % self.ratio == 0:  # a control period began at t0
            self.observer.period(t0)
        return (t0, x, v, a, valve.u, plant.d_applied, ps, pl, float(len(applied)), counter, sent)

    def _missed(self, t: float, kind: str) -> None:
        if self.observer is not None:
            self.observer.missed(t, kind)

    def _record(self, row: tuple) -> None:
        self.rows.append(row)
        self._phys.append(int(round(row[0] * 1e9)), row[_PHYSICS])

    def _periodic(self, now: float) -> None:
        t = self.plant.t
        if self.status_timer.due(self.plant.steps, now):
            plant = self.plant
            self.port.send("PlantStatus", {
                "AppliedVoltage": self.valve.u, "DeadZoneTrue": plant.d_applied,
                "SupplyPressure": plant.supply(t), "LoadPressure": plant.p_load})
            fps, load = self.rate.sample(now)
            jitter = self.pacer.last_lateness if self.pacer is not None else 0.0
            self._timing.append(int(round(t * 1e9)), (
                self.timing.last_latency, jitter, float(self.timing.deadline_misses), fps, load,
                float(self.port.codec.stats.rejected)))
        if self.heartbeat_timer.due(self.plant.steps, now):
            self._heartbeat()

    def _heartbeat_signals(self) -> dict:
        return {"StaleSensorFault": 0, "CommandTimeoutFault": 1 if self.state == NodeState.FailSafe else 0,
                "DeadlineMisses": min(self.timing.deadline_misses, 0xFFFF),
                "RejectedFrames": min(self.port.codec.stats.rejected, 0xFFFF)}

    # ------------------------------------------------------------------ loops

    def _run_realtime(self) -> None:
        clock, h, n = self.clock, self.h, self.n_steps
        self.origin = self.cfg.start_at if self.cfg.start_at is not None else clock() + START_LEAD_S
        self._origin.append(0, (self.origin,))
        pacer = self._start_pacer(h, self.origin, self._rehearsal() if self.cfg.rehearse else None)
        observer = self.observer
        while True:
            skipped = pacer.wait()
            woke = clock()
            instant = min(pacer.tick - 1, n)  # pacer tick 1 is instant 0
            self._drain()
            if skipped:
                # The host stalled: no frames for the skipped instants; the physics integrates them
                # with the commands that arrived meanwhile, each at its own time.
                self.skipped_steps += skipped
                self.timing.stalled(self.plant.t, instant * h, own=pacer.last_stall["own"])
            rows = []
            while self.plant.steps < instant:
                rows.append(self._step(ran=instant - self.plant.steps <= 1 or not skipped))
            if instant < n:
                self._publish_sensors()  # the sample first: the bookkeeping can wait
            self._account()
            for row in rows:
                self._record(row)
            if instant >= n:
                break
            self._periodic(woke)
            work = clock() - woke
            self.work.add(work)
            if observer is not None:
                observer.worked(instant * h, work)
        if self.timing.commands == 0 and self.controller_state is None:
            raise NodeFailure(f"never heard a controller: no ValveCommand and no ControllerHeartbeat in "
                              f"{self.plant.t:g} s on this bus (is one running, on the same bus and port?)")

    def _run_lockstep(self) -> None:
        cfg, clock = self.cfg, self.clock
        self._await_controller(cfg.start_wait_s)
        self._origin.append(0, (math.nan,))
        last = clock()
        counter = self._publish_sensors()
        while True:
            if counter is None:
                raise NodeFailure(f"plant: cannot send the sensor frame at t = {self.plant.t:.4f} s")
            if not self._wait_command(counter, clock() + cfg.reply_timeout_s):
                raise NodeFailure(
                    f"lockstep: no command for the sample at t = {self.plant.t:.4f} s within "
                    f"{cfg.reply_timeout_s:g} s: the controller is not answering on this bus")
            rows = [self._step(ran=True) for _ in range(min(self.ratio, self.n_steps - self.plant.steps))]
            done = self.plant.steps >= self.n_steps
            if not done:  # the next sample goes out before the bookkeeping: the controller works meanwhile
                now = clock()
                counter = self._publish_sensors()
                self.step_time.add(now - last)
                last = now
            self._account()
            for row in rows:
                self._record(row)
            self._periodic(clock())
            if done:
                break

    def _wait_command(self, counter: int, deadline: float) -> bool:
        """Receive until the command echoing ``counter`` arrives or ``deadline``; True if it came."""
        def got(decoded) -> bool:
            self._handle(decoded)
            return decoded[0] == COMMAND and self._echo == counter

        return self.port.wait_for(got, deadline, self.cfg.busy_poll)

    def _await_controller(self, timeout: float) -> None:
        """Lockstep start: heartbeat (Booting) until the controller's heartbeat is heard.

        A lockstep sample is sent once; it must not go out before the controller listens, which
        two nodes started by hand, in either order, cannot otherwise know.
        """
        def heard(decoded) -> bool:
            self._handle(decoded)
            return decoded[0] == "ControllerHeartbeat"

        if not self.port.heartbeat_until(self._heartbeat, heard, timeout, self.heartbeat_timer.cycle_s):
            raise NodeFailure(f"lockstep: no controller heartbeat within {timeout:g} s: "
                              "the controller is not answering on this bus")

    def _finish(self) -> None:
        self._account()
        stopped = self.controller_state == NodeState.Stopped
        self.timing.finish(self.plant.t, peer_stopped=stopped)

    # ------------------------------------------------------------------ results

    def step_log(self) -> dict[str, np.ndarray]:
        return {**self.rows.columns(), **self.commands.columns()}

    def _summary(self) -> dict:
        return {
            "steps": self.plant.steps,
            "sim_time_s": self.plant.t,
            "origin_s": self.origin,
            **self.timing.summary(),
            "latency_model_s": self.cfg.latency_s if self.cfg.lockstep else None,
            "lockstep_step_s": self.step_time.summary() if self.cfg.lockstep else None,
            "skipped_steps": self.skipped_steps,
            "commands_clamped": self.valve.clamped,
            "watchdog_trips": self.watchdog.trips,
            "watchdog_recoveries": self.watchdog.recoveries,
            "controller_state": self.controller_state.name if self.controller_state is not None else None,
        }


def _us(seconds: float | None) -> str:
    return "-" if seconds is None else f"{seconds * 1e6:.0f}"
