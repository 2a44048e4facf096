"""The controller firmware node: the firmware application behind a CAN interface.

It knows no epoch and nothing of the plant's grid, only the frames it receives and its own clock.
In real time it runs one of the two timing models real firmware has (``trigger``, see
:mod:`.timing_models`): synchronised to the bus (``sample``, the default) or on a timer of its own
(``timer``). Either way the reference trajectory starts (t = 0) when the firmware enters Running, with its
first valid sample, and ``stale_after_periods`` stale periods in a row put out the fail-safe
voltage (see :mod:`firmware_sim.app`). Before Running no command is sent.

Lockstep: one control step per sensor frame received, as fast as they come; the reference time is
the step index times the control period, so the run is deterministic.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from firmware_sim.app import FirmwareApp, FirmwareConfig, NodeState

from ..bus.codec import Codec
from ..bus.quantities import COMMAND, SENSORS, command_signals, sample_counter, sensor_signals, sensor_values
from ..errors import NodeFailure
from ..record import RowLog, write_columns_csv
from ..scenario import Scenario
from ..telemetry.blueprint import (
    CONTROLLER,
    CONTROLLER_MAIN,
    CONTROLLER_SAMPLE_SIGNALS,
    CONTROLLER_TIMING,
    ORIGIN_SIGNAL,
)
from ..timing import TimingStats
from .base import NodeBase
from .port import BusPort
from .timing_models import SAMPLE_SPIN_S, TIMER_SPIN_S, TRIGGERS, TimingModels

LOG = logging.getLogger(__name__)

# ``sample_arrival``: the receive timestamp of the sample used, on this node's clock;
# ``sample_taken``: when this node took it in; ``sample_age``: from its arrival to the law's run.
STEP_LOG_COLUMNS = ("t", "x", "x_dot", "x_ddot", "x_d", "u", "u_hat", "d_hat", "e", "sensor_counter", "fresh",
                  "sample_arrival", "sample_taken", "sample_age")
# ``hil controller --export``: the firmware's own view, one row per control period.
EXPORT_COLUMNS = ("t", "x", "x_d", "u", "u_hat", "d_hat", "e")
SAMPLE_MARGIN_S = 0.25e-3  # the default sample-age bound is one sensor cycle plus this


@dataclass(frozen=True)
class ControllerNodeConfig:
    scenario: Scenario
    duration_s: float
    lockstep: bool = False
    trigger: str = "sample"  # "sample" (every second sensor frame) or "timer" (an own 400 Hz timer)
    # sample: a period whose trigger frame is this overdue runs with the held sample, so that the
    # valve still gets its command on time (the plant counts a miss past 1 ms)
    trigger_timeout_s: float = 0.5e-3
    start_at: float | None = None  # timer: clock time of its first tick; None: shortly after the loop starts
    max_sample_age_s: float | None = None  # None: one sensor cycle (DBC) plus SAMPLE_MARGIN_S
    law: str | None = None  # None: as the scenario says
    stale_after_periods: int = 4
    failsafe_voltage_v: float = 0.0
    reply_timeout_s: float = 2.0  # lockstep: sensor frames silent this long means the plant is gone
    start_wait_s: float = 10.0  # how long to wait for the first sensor frame
    busy_poll: bool = True  # lockstep: spin briefly on the socket before sleeping in select
    rehearse: bool = True  # real time: rehearse the period's hot path while the node spins
    spin_s: float | None = None  # how long before a period (timer) or a due trigger frame (sample) the node
    # stops sleeping and spins; None: TIMER_SPIN_S or SAMPLE_SPIN_S


class ControllerNode(TimingModels, NodeBase):
    KIND = CONTROLLER

    def __init__(self, cfg: ControllerNodeConfig, port: BusPort, telemetry, clock=time.perf_counter) -> None:
        s = cfg.scenario
        super().__init__(cfg, port, telemetry, clock, s.control_dt)
        if cfg.trigger not in TRIGGERS:
            raise ValueError(f"trigger must be one of {TRIGGERS}, got {cfg.trigger!r}")
        self.app = FirmwareApp(FirmwareConfig(
            params=s.controller_params(cfg.law), trajectory=s.trajectory(),
            stale_after_periods=cfg.stale_after_periods, failsafe_voltage_v=cfg.failsafe_voltage_v))
        self.T = s.control_dt
        self.n_steps = int(round(cfg.duration_s / self.T))
        cycle = port.codec.cycle_time_s(SENSORS)
        self.every = max(1, round(self.T / cycle))  # sensor frames per control period
        self.max_age = cfg.max_sample_age_s if cfg.max_sample_age_s is not None else cycle + SAMPLE_MARGIN_S
        default_spin = TIMER_SPIN_S if cfg.trigger == "timer" else SAMPLE_SPIN_S
        self.spin_s = cfg.spin_s if cfg.spin_s is not None else default_spin
        self.origin: float | None = None  # real time: clock time of reference time 0
        self.t_ref = 0.0
        self.rows = RowLog(STEP_LOG_COLUMNS)
        self.steps_done = 0
        self.overruns = 0  # periods whose work ran past the next period's start
        self.skipped_periods = 0  # periods skipped in host stalls
        self.skips: list[tuple[float, int, bool]] = []  # (reference time, periods, own) of each stall
        self.stale_periods = 0  # periods run with the held sample
        self.sample_age = TimingStats()  # from a sample's arrival to the law's run with it
        self.plant_state: NodeState | None = None  # from its heartbeat (the codec checked the range)
        self._newest: tuple | None = None  # the newest sample: (signals, counter, arrival, taken in)
        self._used: tuple | None = None  # the sample the last period used
        self._frames_since_run = 0
        self._main = telemetry.group(CONTROLLER, CONTROLLER_MAIN)
        self._timing = telemetry.group(CONTROLLER, CONTROLLER_TIMING)
        self._samples = telemetry.group(CONTROLLER, CONTROLLER_SAMPLE_SIGNALS)
        self._origin = telemetry.group(CONTROLLER, (ORIGIN_SIGNAL,))

    @property
    def state(self) -> NodeState:
        return self.app.state

    @state.setter
    def state(self, value: NodeState) -> None:
        self.app.state = value

    @property
    def sim_time(self) -> float:
        return self.t_ref

    # ------------------------------------------------------------------ bus

    def _handle(self, decoded) -> bool:
        """Take in one accepted frame; True when it is a sensor frame that triggers a period."""
        name, sig = decoded
        if name == SENSORS:
            self._newest = (sig, sample_counter(sig), self.port.arrival(), self.clock())
            self._frames_since_run += 1
            return self._frames_since_run >= self.every or self.origin is None
        if name == "PlantHeartbeat":
            self.plant_state = NodeState(int(sig["NodeState"]))
        return False

    def _drain(self) -> None:
        self.port.drain(self._handle)

    def _young_sample(self, at: float) -> tuple | None:
        """The newest sample if no period used it yet and it arrived at most ``max_sample_age_s``
        before clock time ``at``, else None."""
        newest = self._newest
        if newest is not None and newest is not self._used and at - newest[2] <= self.max_age:
            return newest
        return None

    def _rehearsal(self, drain: bool):
        """What the node runs while it spins before a period.

        With ``drain``, a call takes in one frame already queued, for real; when none is (or
        without ``drain``) it runs the period's hot path on scratch copies: the newest sample
        through a scratch plant codec and a scratch controller codec, a copy of the firmware (its
        state is immutable, so the copy shares nothing that the real one changes), and the
        command's encoding. Nothing is sent. Each call does one bounded piece.
        """
        db = self.port.codec.db
        plant_side, own_side = Codec("Plant", db=db), Codec("Controller", db=db)
        blank = sensor_signals(0.0, 0.0, 0.0)

        def rehearse() -> None:
            if drain and self.port.drain(self._handle, limit=1):
                return
            sample = self._newest[0] if self._newest is not None else blank
            frame = plant_side.encode(SENSORS, sensor_signals(*sensor_values(sample)))
            own_side.reset_sequence()
            decoded = own_side.decode(frame) if frame is not None else None
            app = copy.copy(self.app)
            if decoded is not None:
                sig = decoded[1]
                app.on_sensors(*sensor_values(sig), sample_counter(sig))
            cmd = app.update(self.t_ref)
            own_side.encode(COMMAND, command_signals(cmd.u, cmd.sensor_counter))

        return rehearse

    # ------------------------------------------------------------------ one period

    def _control(self, t_ref: float, sample: tuple | None, now: float) -> None:
        """One control period at reference time ``t_ref`` with a new sample, or None to hold."""
        app = self.app
        self.t_ref = t_ref
        if sample is not None:
            sig, counter, arrival, _ = sample
            # taken when it arrived, on the reference time scale (lockstep: the period's time)
            t_sample = arrival - self.origin if self.origin is not None else t_ref
            app.on_sensors(*sensor_values(sig), counter, t_sample)
            self._used = sample
            self._frames_since_run = 0
        elif self.app.state != NodeState.Booting:
            self.stale_periods += 1
        cmd = app.update(t_ref)
        self.port.send(COMMAND, command_signals(cmd.u, cmd.sensor_counter))
        if sample is not None:
            self.sample_age.add(max(now - sample[2], 0.0))
        y, diag = cmd.sensors, cmd.diagnostics
        arrival, taken = self._used[2:] if self._used is not None else (math.nan, math.nan)
        ns = int(round(t_ref * 1e9))
        fresh = 1.0 if sample is not None else 0.0
        if self.steps_done == 0:
            self._origin.append(0, (math.nan if self.origin is None else self.origin,))
        self._samples.append(ns, (float(cmd.sensor_counter), taken, fresh))
        if diag is not None:
            self.rows.append((t_ref, y.x, y.x_dot, y.x_ddot, cmd.reference[0], cmd.u, diag.u_hat, diag.d_hat, diag.e,
                              float(cmd.sensor_counter), fresh, arrival, taken, now - arrival))
            self._main.append(ns, (cmd.reference[0], cmd.u, diag.u_hat, diag.d_hat, diag.e, y.x - cmd.reference[0]))
        else:
            nan = math.nan
            self.rows.append((t_ref, nan, nan, nan, cmd.reference[0], cmd.u, nan, nan, nan, float(cmd.sensor_counter),
                              fresh, arrival, taken, now - arrival))
        if app.state != self._reported_state and app.state == NodeState.FailSafe:
            LOG.warning("controller: no valid sensor sample for %d periods: fail-safe output %.2f V",
                        self.cfg.stale_after_periods, self.cfg.failsafe_voltage_v)
        elif app.state != self._reported_state and app.state == NodeState.Fault:
            pl = app.plausibility
            LOG.warning("controller: the sensor's signals disagree (x against the integral of x': %.3f mm off, "
                        "x' against the integral of x'': %.2f mm/s off): fail-safe output %.2f V",
                        1e3 * pl.position_residual, 1e3 * pl.velocity_residual, self.cfg.failsafe_voltage_v)
        self._note_state(t_ref)
        self.steps_done += 1
        self._periodic(self.steps_done - 1, diag)

    def _periodic(self, k: int, diag) -> None:
        now = self.clock()
        if self.status_timer.due(k, now):
            d = diag
            self.port.send("ControllerStatus", {
                "EquivalentControl": d.u_hat if d else 0.0, "DeadZoneEstimate": d.d_hat if d else 0.0,
                "CombinedError": d.e if d else 0.0, "LoopOverruns": min(self.overruns, 4095)})
            fps, _ = self.rate.sample(now)
            jitter = self.pacer.last_lateness if self.pacer is not None else 0.0
            self._timing.append(int(round(self.t_ref * 1e9)),
                                (jitter, float(self.overruns), fps, float(self.port.codec.stats.rejected)))
        if self.heartbeat_timer.due(k, now):
            self._heartbeat()

    def _heartbeat_signals(self) -> dict:
        return {"StaleSensorFault": 1 if self.app.stale_sensor_fault else 0, "CommandTimeoutFault": 0,
                "DeadlineMisses": min(self.overruns + self.skipped_periods, 0xFFFF),
                "RejectedFrames": min(self.port.codec.stats.rejected, 0xFFFF)}

    def status_text(self) -> str:
        """One line for the terminal (hil.nodes.status)."""
        age = self.sample_age
        p50, p99 = age.percentile(50), age.percentile(99)
        return (f"controller {self.app.state.name:8s} t {self.t_ref:7.2f} s  "
                f"sample age p50/p99 {_us(p50)}/{_us(p99)} us  "
                f"stale periods {self.stale_periods}  fail-safes {self.app.stale_events}  "
                f"plausibility faults {self.app.plausibility_events}")

    def _done(self, t_ref: float) -> bool:
        return t_ref > (self.n_steps - 0.5) * self.T

    def _booting(self, give_up: float) -> None:
        """Before the first sample: fail after ``start_wait_s``."""
        if self.clock() > give_up:
            raise NodeFailure(f"no sensor frame within {self.cfg.start_wait_s:g} s: "
                              "the plant is not publishing on this bus")

    # ------------------------------------------------------------------ loops

    def _run_lockstep(self) -> None:
        cfg, clock = self.cfg, self.clock
        k = 0
        if self.n_steps > 0:
            self._await_first_sample(cfg.start_wait_s)
        while k < self.n_steps:
            if k > 0 and not self.port.wait_for(self._handle, clock() + cfg.reply_timeout_s, cfg.busy_poll):
                raise NodeFailure(f"lockstep: no sensor frame for {cfg.reply_timeout_s:g} s after control "
                                  f"step {k}: the plant is not publishing on this bus")
            self._control(k * self.T, self._newest, clock())
            k += 1

    def _await_first_sample(self, timeout: float) -> None:
        """Lockstep start: heartbeat (Booting) every cycle until the plant's first sample.

        The plant sends its first sample only once it has heard this heartbeat, so the two nodes
        can be started in either order; a plant heartbeat is answered at once.
        """
        def handle(decoded) -> bool:
            if decoded[0] == "PlantHeartbeat":  # the plant is listening: answer at once, it waits for this
                self._heartbeat()
            return self._handle(decoded)

        if not self.port.heartbeat_until(self._heartbeat, handle, timeout, self.heartbeat_timer.cycle_s,
                                         self.cfg.busy_poll):
            raise NodeFailure(f"lockstep: no sensor frame within {timeout:g} s: "
                              "the plant is not publishing on this bus")

    # ------------------------------------------------------------------ results

    def step_log(self) -> dict[str, np.ndarray]:
        return self.rows.columns()

    def write_export(self, path) -> None:
        """The firmware's own view as CSV: one row per control period, :data:`EXPORT_COLUMNS`."""
        rec = self.step_log()
        write_columns_csv(path, {name: rec[name] for name in EXPORT_COLUMNS})

    def _summary(self) -> dict:
        return {
            "trigger": "lockstep" if self.cfg.lockstep else self.cfg.trigger,
            "steps": self.steps_done,
            "sim_time_s": self.t_ref,
            "origin_s": self.origin,
            "max_sample_age_s": self.max_age,
            "sample_age_s": self.sample_age.summary(),
            "stale_periods": self.stale_periods,
            "stale_sensor_events": self.app.stale_events,
            "plausibility_faults": self.app.plausibility_events,
            "loop_overruns": self.overruns,
            "skipped_periods": self.skipped_periods,
            "host_stalls_s": [(t, n) for t, n, own in self.skips if not own],
            "own_stalls_s": [(t, n) for t, n, own in self.skips if own],
            "plant_state": self.plant_state.name if self.plant_state is not None else None,
        }


def _us(seconds: float | None) -> str:
    return "-" if seconds is None else f"{seconds * 1e6:.0f}"
