"""The control laws the firmware can run, by name: each is pure and has the same signature,

    u, new_state, diagnostics = law.step(params, state, sensors, reference)

so any of them runs in the same :class:`firmware_sim.app.FirmwareApp` shell, in process, over the
bus and in the batch simulator.

- ``fuzzy``: the paper's adaptive fuzzy dead-zone compensation (the default);
- ``nocomp``: the same sliding law with d_hat = 0;
- ``inverse``: the sliding law through the exact inverse of the true dead-zone, which no real
  controller knows: the upper bound of what compensation can achieve;
- ``pid``: PID on position with velocity and acceleration feedforward, the industrial default.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

from . import control_law as cl


class Law(NamedTuple):
    name: str
    initial_state: Callable[[cl.ControllerParams], cl.ControllerState]
    step: Callable
    summary: str


def _zero_integral(params: cl.ControllerParams) -> cl.ControllerState:
    return cl.ControllerState((0.0,))


LAWS: dict[str, Law] = {
    "fuzzy": Law("fuzzy", cl.initial_state, cl.step, "adaptive fuzzy dead-zone compensation (the paper)"),
    "nocomp": Law("nocomp", cl.initial_state, cl.step_nocomp, "the same sliding law, d_hat = 0"),
    "inverse": Law("inverse", cl.initial_state, cl.step_inverse,
                   "the sliding law through the exact dead-zone inverse (knows the true dead-zone)"),
    "pid": Law("pid", _zero_integral, cl.step_pid, "PID on position with velocity feedforward"),
}
LAW_NAMES = tuple(LAWS)


def get_law(name: str) -> Law:
    try:
        return LAWS[name]
    except KeyError:
        raise ValueError(f"unknown law {name!r}: choose one of {', '.join(LAW_NAMES)}") from None
