"""Which DBC signal carries which physical quantity: the one map between the bus and the model.

The plant's sample (x [m], x' [m/s], x'' [m/s^2]) travels in ``PlantSensors``; the valve voltage
u [V] in ``ValveCommand``, with the alive counter of the sample it answers. The nodes, the trace
replay and their rehearsals pack and unpack through these functions, so a signal renamed in the
DBC is renamed here and nowhere else. Frame layouts, scaling and ranges stay in the DBC.
"""

from __future__ import annotations

from collections.abc import Mapping

from .dbc import COUNTER_SIGNAL

SENSORS = "PlantSensors"
COMMAND = "ValveCommand"
#: x, x', x'' in that order, with the unit the DBC gives each
SENSOR_SIGNALS: tuple[tuple[str, str], ...] = (("Position", "m"), ("Velocity", "m/s"), ("Acceleration", "m/s^2"))
VOLTAGE = ("ValveVoltage", "V")
ANSWERS = "SensorCounter"  # the E2E counter of the sample a command was computed from

_X, _X_DOT, _X_DDOT = (name for name, _ in SENSOR_SIGNALS)
_U = VOLTAGE[0]


def sensor_signals(x: float, x_dot: float, x_ddot: float) -> dict[str, float]:
    """The ``PlantSensors`` signals of a sample (the codec adds the E2E counter and CRC)."""
    return {_X: x, _X_DOT: x_dot, _X_DDOT: x_ddot}


def sensor_values(signals: Mapping[str, float]) -> tuple[float, float, float]:
    """x, x', x'' of decoded ``PlantSensors`` signals."""
    return signals[_X], signals[_X_DOT], signals[_X_DDOT]


def sample_counter(signals: Mapping[str, float]) -> int:
    """The alive counter of decoded ``PlantSensors`` signals: what a command answering it echoes."""
    return int(signals[COUNTER_SIGNAL])


def command_signals(u: float, sensor_counter: int) -> dict[str, float]:
    """The ``ValveCommand`` signals of a voltage answering the sample of ``sensor_counter``."""
    return {_U: u, ANSWERS: sensor_counter}


def command_voltage(signals: Mapping[str, float]) -> float:
    """u of decoded ``ValveCommand`` signals."""
    return signals[_U]


def command_answers(signals: Mapping[str, float]) -> int:
    """The counter of the sample a decoded ``ValveCommand`` answers."""
    return int(signals[ANSWERS])
