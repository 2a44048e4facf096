"""The firmware application: node state machine, sensor watchdog and the control step, no I/O.

Like a controller in ros2_control, it is called in a read -> update -> write cycle by a thin shell
(the CAN node in :mod:`hil.nodes.controller`, or a test): the shell hands it decoded sensor samples
(:meth:`FirmwareApp.on_sensors`), calls :meth:`FirmwareApp.update` once per control period and puts
the returned command on the bus. The shell owns the clock and the bus; this class owns everything a
controller decides. The control law is the one ``params.law`` names (:mod:`firmware_sim.laws`).

Node states follow the DBC's NodeState value table: Booting until the first valid sensor sample,
Running, FailSafe while sensor samples are stale (none for ``stale_after_periods`` control periods),
Fault while the sensor's signals disagree with each other (:mod:`firmware_sim.plausibility`: a
stuck sensor, which E2E cannot see). In FailSafe and Fault the output is the defined fail-safe
voltage and the adaptation is frozen, so bad data never trains the estimator. Fresh, plausible
samples bring it back to Running.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

from . import plausibility
from .control_law import ControllerParams, Diagnostics, Reference, Sensors
from .laws import get_law


class NodeState(IntEnum):
    """The node state machine. Names and values are the DBC's NodeStateTable (tests/test_dbc.py
    holds them to it): a state goes on the bus as its value and into summaries as its name."""

    Booting = 0
    Running = 1
    Fault = 2
    FailSafe = 3
    Stopped = 4


@dataclass(frozen=True)
class FirmwareConfig:
    params: ControllerParams
    trajectory: object  # has sample(t) -> (x_d, x_d', x_d'', x_d''')
    stale_after_periods: int = 4  # control periods without a fresh sensor sample before fail-safe
    failsafe_voltage_v: float = 0.0  # a closed valve holds the load
    plausibility: plausibility.PlausibilityParams = plausibility.PlausibilityParams()


class Command(NamedTuple):
    u: float  # valve voltage to send, V
    sensor_counter: int  # alive counter of the sensor sample it was computed from
    reference: tuple[float, float, float, float]
    sensors: Sensors | None  # the sample used (None when none was fresh)
    diagnostics: Diagnostics | None  # None when the output is the fail-safe voltage


class FirmwareApp:
    def __init__(self, config: FirmwareConfig) -> None:
        self.config = config
        self.law = get_law(config.params.law)
        self.state = NodeState.Booting
        self.control_state = self.law.initial_state(config.params)
        self.stale_sensor_fault = False
        self.stale_events = 0  # transitions into fail-safe
        self.plausibility = plausibility.INITIAL
        self._sample: Sensors | None = None
        self._sample_t: float | None = None
        self._counter = 0
        self._fresh = False
        self._periods_without_sample = 0

    @property
    def plausibility_events(self) -> int:
        return self.plausibility.trips

    def on_sensors(self, x: float, x_dot: float, x_ddot: float, counter: int, t: float | None = None) -> None:
        """A valid sensor sample arrived (the shell has checked CRC, counter and range); ``t``: when
        it was taken, on the reference time scale (None: at the next period's time)."""
        self._sample = Sensors(x, x_dot, x_ddot)
        self._sample_t = t
        self._counter = counter
        self._fresh = True

    def update(self, t: float) -> Command:
        """One control period at reference time ``t``: the command to send."""
        cfg = self.config
        ref = cfg.trajectory.sample(t)
        if self._fresh:
            self._fresh = False
            self._periods_without_sample = 0
            y = self._sample
            self.plausibility = plausibility.check(cfg.plausibility, self.plausibility,
                                                   t if self._sample_t is None else self._sample_t, y.x, y.x_dot,
                                                   y.x_ddot)
            if self.plausibility.fault:
                self.state = NodeState.Fault
                return Command(cfg.failsafe_voltage_v, self._counter, ref, None, None)
            if self.state != NodeState.Running:
                self.state = NodeState.Running
                self.stale_sensor_fault = False
            u, self.control_state, diag = self.law.step(cfg.params, self.control_state, y, Reference(*ref))
            return Command(u, self._counter, ref, y, diag)
        self._periods_without_sample += 1
        if self.state == NodeState.Running and self._periods_without_sample >= cfg.stale_after_periods:
            self.state = NodeState.FailSafe
            self.stale_sensor_fault = True
            self.stale_events += 1
        if self.state == NodeState.Running:
            # A single late sample: hold the last one for this period (zero-order hold).
            y = self._sample
            u, self.control_state, diag = self.law.step(cfg.params, self.control_state, y, Reference(*ref))
            return Command(u, self._counter, ref, y, diag)
        return Command(cfg.failsafe_voltage_v, self._counter, ref, None, None)
