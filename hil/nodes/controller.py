"""The controller firmware node: the firmware application behind a CAN interface.

Real time (the default): a 400 Hz loop on the wall clock. Each period it takes the newest valid
sensor sample; a sample counts as this period's when it arrived at most ``sample_max_age_s`` before
the period began, otherwise the node waits up to ``sample_window_s`` for one (the plant publishes at
twice the control rate, on a grid shared through ``epoch``, so this picks the sample taken at the
start of the period, and the plant gets its command within the same plant step). Arrival is the
frame's receive timestamp (:meth:`BusPort.arrival`). Then
:meth:`FirmwareApp.update` decides the command, which is sent at once. If no valid sample comes for
``stale_after_periods`` periods the firmware outputs its fail-safe voltage and reports a stale-sensor
fault (see :mod:`firmware_sim.app`).

Lockstep: one control step per sensor frame received, as fast as they come; the reference time is
the step index times the control period, so the run is deterministic.
"""

from __future__ import annotations

import copy
import logging
import time
from dataclasses import dataclass

import numpy as np

from firmware_sim.app import BOOTING, FAILSAFE, STOPPED, FirmwareApp, FirmwareConfig

from ..bus.codec import Codec
from ..errors import NodeFailure
from ..record import rows_to_columns
from ..scenario import Scenario
from ..telemetry.ab import ab_counter
from ..telemetry.blueprint import CONTROLLER, CONTROLLER_SIGNALS
from ..timing import Pacer, TimingStats
from .pacing import pacer_summary, start_pacer
from .port import BusPort, CycleTimer, RateMeter

LOG = logging.getLogger(__name__)


RECORD_COLUMNS = ("t", "x", "x_dot", "x_ddot", "x_d", "u", "u_hat", "d_hat", "e", "sensor_counter", "fresh")


@dataclass(frozen=True)
class ControllerNodeConfig:
    scenario: Scenario
    duration_s: float
    lockstep: bool = False
    epoch: float | None = None  # perf_counter time of control step 0; None: start now
    compensation: bool | None = None  # None: as the scenario says
    stale_after_periods: int = 4
    failsafe_voltage_v: float = 0.0
    # On a shared grid (``epoch``) the period's sample is sent at or after the period starts, so a
    # sample counts as the period's only if it arrived after that; the margin covers reading the
    # timestamp against this node's clock. (The plant withholds the sample of a step more than
    # half a step late, so the previous step's cannot come near the period start.) Without a
    # shared grid (the plant's phase unknown) the newest sample counts if it is at most half a
    # sensor cycle (the DBC's) plus the margin old; otherwise the node waits for the next one,
    # which comes within the window: the command then follows a sample closely.
    sample_max_age_s: float = 0.1e-3
    # How long into the period the node waits for the period's sample before it runs with the
    # older one. A plant step that the host held up sends its sample late, and its deadline
    # moves with it: waiting most of the period (up to 80 % of it) lets the command still make
    # that deadline. A lost sample costs a command from the older one, late in the period.
    sample_window_s: float = 2.0e-3
    # Wake this long before the period starts, to take in the frames already queued (own echoes,
    # status frames, the previous sample) before the period's sample arrives: then that sample is
    # handled the moment it comes, and the command goes straight out.
    drain_lead_s: float = 0.0
    reply_timeout_s: float = 2.0  # lockstep: sensor frames silent this long means the plant is gone
    start_wait_s: float = 10.0
    busy_poll: bool = True  # spin briefly on the socket before sleeping in select while waiting for a sample
    rehearse: bool = True  # real time: rehearse the period's hot path while the pacer spins
    spin_s: float = 0.6e-3  # real time: how long before the period the pacer stops sleeping


class ControllerNode:
    def __init__(self, cfg: ControllerNodeConfig, port: BusPort, telemetry, clock=time.perf_counter) -> None:
        s = cfg.scenario
        self.cfg = cfg
        self.port = port
        self.clock = clock
        self.tel = telemetry
        self.app = FirmwareApp(FirmwareConfig(
            params=s.controller_params(cfg.compensation), trajectory=s.trajectory(),
            stale_after_periods=cfg.stale_after_periods, failsafe_voltage_v=cfg.failsafe_voltage_v))
        self.T = s.control_dt
        self._set_sample_rules()
        self.n_steps = int(round(cfg.duration_s / self.T))
        codec = port.codec
        self.status_timer = CycleTimer(codec.cycle_time_s("ControllerStatus"), self.T, cfg.lockstep)
        self.heartbeat_timer = CycleTimer(codec.cycle_time_s("ControllerHeartbeat"), self.T, cfg.lockstep)
        choices = codec.message("ControllerHeartbeat").get_signal_by_name("NodeState").choices
        self.state_value = {str(name): value for value, name in choices.items()}
        self.rows: list[tuple] = []
        self.work = TimingStats()  # real time: busy time of a period, waiting for the sample excluded
        self.steps_done = 0
        self.overruns = 0
        self.late_samples = 0  # periods that had to use an older sample
        self.plant_state = None
        self.pacer: Pacer | None = None
        self.background_threads = 0  # threads put under SCHED_IDLE when the real-time loop started
        self.rate = RateMeter(port, codec.bitrate)
        self.state_changes: list[tuple[float, str]] = [(0.0, BOOTING)]
        self._reported_state = BOOTING
        self._fresh = False  # a sample arrived since the last period's command
        self._sample_arrival = 0.0  # when the newest sample reached this node, on its clock
        self._last_sensors = {"Position": 0.0, "Velocity": 0.0, "Acceleration": 0.0}
        self._main = telemetry.group(CONTROLLER, CONTROLLER_SIGNALS[:6])
        self._timing = telemetry.group(CONTROLLER, CONTROLLER_SIGNALS[6:])
        self.ab = ab_counter(telemetry)  # --rerun-ab: loop figures for windows with and without telemetry

    # ------------------------------------------------------------------ bus

    def _handle(self, decoded) -> bool:
        name, sig = decoded
        if name == "PlantSensors":
            self.app.on_sensors(sig["Position"], sig["Velocity"], sig["Acceleration"], int(sig["E2E_Counter"]))
            self._last_sensors = sig
            self._fresh = True
            self._sample_arrival = self.port.arrival(self.clock())
            return True
        if name == "PlantHeartbeat":
            self.plant_state = int(sig["NodeState"])
        return False

    def _set_sample_rules(self) -> None:
        """The period's sample rules from the configuration (which ``epoch`` may be set into late)."""
        cfg = self.cfg
        self.sample_max_age_s = cfg.sample_max_age_s + (
            0.0 if cfg.epoch is not None else 0.5 * self.port.codec.cycle_time_s("PlantSensors"))
        self.sample_window_s = min(cfg.sample_window_s, 0.8 * self.T)

    def _has_sample_since(self, period_start: float) -> bool:
        """Whether a sample came since the last command and is this period's: it reached the node
        at most ``sample_max_age_s`` (see :class:`ControllerNodeConfig`) before ``period_start``,
        by its receive timestamp."""
        return self._fresh and self._sample_arrival >= period_start - self.sample_max_age_s

    def _drain(self) -> None:
        self.port.drain(self._handle)

    def _rehearsal(self):
        """What the pacer runs while it spins before a period (see :class:`~hil.timing.Pacer`).

        A call takes in one frame already queued (the mid-period sample, an own echo, a status
        frame), for real, so that the period starts with an empty queue; when none is queued it
        runs the period's hot path on scratch copies: the newest sample through a scratch plant
        codec and a scratch controller codec, a copy of the firmware (its state is immutable, so
        the copy shares nothing that the real one changes), and the command's encoding. Nothing
        is sent. Each call does one bounded piece, so the pacer can tell whether the next fits.
        """
        db = self.port.codec.db
        plant_side, own_side = Codec("Plant", db=db), Codec("Controller", db=db)
        signals = ("Position", "Velocity", "Acceleration")

        def rehearse() -> None:
            # A queued frame is real work: one a call, so that each call's cost stays predictable.
            if self.port.drain(self._handle, limit=1):
                return
            sample = self._last_sensors
            frame = plant_side.encode("PlantSensors", {k: sample[k] for k in signals})
            own_side.reset_sequence()
            decoded = own_side.decode(frame) if frame is not None else None
            app = copy.copy(self.app)
            if decoded is not None:
                sig = decoded[1]
                app.on_sensors(sig["Position"], sig["Velocity"], sig["Acceleration"], int(sig["E2E_Counter"]))
            cmd = app.update(self.steps_done * self.T)
            own_side.encode("ValveCommand", {"ValveVoltage": cmd.u, "SensorCounter": cmd.sensor_counter})

        return rehearse

    def _wait_sample(self, deadline: float) -> bool:
        """Receive until a sensor sample arrives or ``deadline``; True if one came."""
        return self.port.wait_for(self._handle, deadline, self.cfg.busy_poll)

    # ------------------------------------------------------------------ one period

    def _control(self, k: int, fresh: bool) -> None:
        t = k * self.T
        cmd = self.app.update(t)
        self.port.send("ValveCommand", {"ValveVoltage": cmd.u, "SensorCounter": cmd.sensor_counter})
        y, diag = cmd.sensors, cmd.diagnostics
        ns = int(round(t * 1e9))
        if diag is not None:
            self.rows.append((t, y.x, y.x_dot, y.x_ddot, cmd.reference[0], cmd.u, diag.u_hat, diag.d_hat, diag.e,
                              float(cmd.sensor_counter), 1.0 if fresh else 0.0))
            self._main.append(ns, (cmd.reference[0], cmd.u, diag.u_hat, diag.d_hat, diag.e, y.x - cmd.reference[0]))
        else:
            nan = float("nan")
            self.rows.append((t, nan, nan, nan, cmd.reference[0], cmd.u, nan, nan, nan, float(cmd.sensor_counter), 0.0))
        if self.app.state != self._reported_state:
            self._reported_state = self.app.state
            self.state_changes.append((t, self.app.state))
            self.tel.state(CONTROLLER, ns, self.app.state)
            if self.app.state == FAILSAFE:
                LOG.warning("controller: no valid sensor sample for %d periods: fail-safe output %.2f V",
                            self.cfg.stale_after_periods, self.cfg.failsafe_voltage_v)
        now = self.clock()
        if self.status_timer.due(k, now):
            d = diag
            self.port.send("ControllerStatus", {
                "EquivalentControl": d.u_hat if d else 0.0, "DeadZoneEstimate": d.d_hat if d else 0.0,
                "CombinedError": d.e if d else 0.0, "LoopOverruns": min(self.overruns, 4095)})
            fps, _ = self.rate.sample(now)
            jitter = self.pacer.last_lateness if self.pacer is not None else 0.0
            self._timing.append(ns, (jitter, float(self.overruns), fps, float(self.port.codec.stats.rejected)))
        if self.heartbeat_timer.due(k, now):
            self._heartbeat()
        self.steps_done = k + 1

    def _heartbeat(self) -> None:
        self.port.send("ControllerHeartbeat", {
            "NodeState": self.state_value[self.app.state],
            "StaleSensorFault": 1 if self.app.stale_sensor_fault else 0,
            "CommandTimeoutFault": 0,
            "DeadlineMisses": min(self.overruns, 0xFFFF),
            "RejectedFrames": min(self.port.codec.stats.rejected, 0xFFFF),
        })

    # ------------------------------------------------------------------ loops

    def run(self) -> None:
        self.tel.state(CONTROLLER, 0, BOOTING)
        try:
            if self.cfg.lockstep:
                self._run_lockstep()
            else:
                self._run_realtime()
        finally:
            self.app.state = STOPPED
            self.tel.state(CONTROLLER, int(round(self.steps_done * self.T * 1e9)), STOPPED)
            self.state_changes.append((self.steps_done * self.T, STOPPED))
            self._heartbeat()

    def _run_realtime(self) -> None:
        cfg, clock = self.cfg, self.clock
        start = cfg.epoch if cfg.epoch is not None else clock() + 0.05
        self._set_sample_rules()
        lead = cfg.drain_lead_s
        self.pacer, self.background_threads = start_pacer(
            self.T, start - lead, cfg.spin_s, clock, self._rehearsal() if cfg.rehearse else None, self.tel)
        pacer = self.pacer
        ab = self.ab
        k = 0
        while k < self.n_steps:
            skipped = pacer.wait()
            if skipped:
                self.overruns += skipped
                k += skipped
                if k >= self.n_steps:
                    break
            period_start = pacer.deadline(pacer.tick) + lead
            woke = clock()
            self._drain()
            waited = 0.0
            if not self._has_sample_since(period_start):
                wait_start = clock()
                if not self._wait_sample(period_start + self.sample_window_s):
                    self._drain()  # held up past the window, the node may find the sample queued
                    if not self._has_sample_since(period_start):
                        self.late_samples += 1
                waited = clock() - wait_start
            self._control(k, self._fresh)
            self._fresh = False
            work = clock() - woke - waited
            self.work.add(work)
            if ab is not None:
                ab.period(k * self.T)
                ab.worked(k * self.T, work)
            if clock() > pacer.deadline(pacer.tick + 1) + lead:
                self.overruns += 1
            k += 1

    def _run_lockstep(self) -> None:
        cfg, clock = self.cfg, self.clock
        k = 0
        if self.n_steps > 0:
            self._await_first_sample(cfg.start_wait_s)
        while k < self.n_steps:
            if k > 0:
                self._fresh = False
                if not self._wait_sample(clock() + cfg.reply_timeout_s):
                    raise NodeFailure(f"lockstep: no sensor frame for {cfg.reply_timeout_s:g} s after control "
                                      f"step {k}: the plant is not publishing on this bus")
            self._control(k, True)
            k += 1

    def _await_first_sample(self, timeout: float) -> None:
        """Lockstep start: heartbeat (Booting) every cycle until the plant's first sample.

        The plant sends its first sample only once it has heard this heartbeat, so the two nodes
        can be started in either order.
        """
        self._fresh = False
        if not self.port.heartbeat_until(self._heartbeat, self._handle, timeout, self.heartbeat_timer.cycle_s,
                                         self.cfg.busy_poll):
            raise NodeFailure(f"lockstep: no sensor frame within {timeout:g} s: "
                              "the plant is not publishing on this bus")

    # ------------------------------------------------------------------ results

    def record(self) -> dict[str, np.ndarray]:
        return rows_to_columns(self.rows, RECORD_COLUMNS)

    def report(self) -> dict:
        pacer = self.pacer
        return {
            "node": "controller",
            "mode": "lockstep" if self.cfg.lockstep else "realtime",
            "steps": self.steps_done,
            "sim_time_s": self.steps_done * self.T,
            "state": self.app.state,
            "state_changes": self.state_changes,
            "stale_sensor_events": self.app.stale_events,
            "loop_overruns": self.overruns,
            "late_samples": self.late_samples,
            **pacer_summary(pacer, self.background_threads),
            "work_s": self.work.summary(),
            "telemetry_ab": self.ab.summary() if self.ab is not None else None,
            "skipped_periods": pacer.missed if pacer is not None else 0,
            "plant_state": self.plant_state,
            "bus": self.port.summary(),
        }
