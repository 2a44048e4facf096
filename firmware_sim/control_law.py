"""The adaptive fuzzy control law with dead-zone compensation (Bessa, Dutra, Kreuzer).

One control step is a pure function, in the style of firmware that could be ported to C:

    u, new_state, diagnostics = step(params, state, sensors, reference)

It touches no clock, no bus and no global; its state is a fixed-size tuple of the N rule outputs
D_hat. The process around it (a CAN node, or the in-process simulator) does the I/O.

The law, eq. (lei), with -kappa*e outside b^-1 as written in the paper:

    u_hat = b^-1 (a^T x + x_d''' - c1 x~'' - c0 x~')      equivalent control
    u     = u_hat + d_hat(u_hat) - kappa e                 e = x~'' + c1 x~' + c0 x~
    D_hat' = -phi e Psi(u_hat)                             eq. (adapta), forward Euler at the control rate

with c0 = lambda^2, c1 = 2 lambda (a double pole at -lambda), b from the nominal model at the
P_L estimated from the force balance and sgn(u_hat), and u saturated to the valve's input range.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

from .fuzzy import PAPER_CENTRES_V, active_rules
from .model import NominalModel


@dataclass(frozen=True)
class ControllerParams:
    model: NominalModel
    lambda_rad_s: float = 8.0  # error dynamics p^2 + c1 p + c0 with a double root at -lambda
    kappa: float = 1.0  # gain on the combined error e, in V per m/s^2
    phi: float = 0.5  # adaptation rate of the fuzzy rule outputs
    centres_v: tuple[float, ...] = PAPER_CENTRES_V
    sample_period_s: float = 1.0 / 400.0
    u_limit_v: float = 10.0  # the valve's input range is +-u_limit_v
    compensation: bool = True  # False: d_hat = 0 and no adaptation (the uncompensated baseline)
    # Derived once, not per step: c = [c0, c1, 1] with p^2 + c1 p + c0 = (p + lambda)^2.
    c0: float = field(init=False)
    c1: float = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "c0", self.lambda_rad_s * self.lambda_rad_s)
        object.__setattr__(self, "c1", 2.0 * self.lambda_rad_s)


class ControllerState(NamedTuple):
    d_hat_rules: tuple[float, ...]  # D_hat, one output per fuzzy rule


class Sensors(NamedTuple):
    x: float  # m
    x_dot: float  # m/s
    x_ddot: float  # m/s^2


class Reference(NamedTuple):
    x_d: float
    x_d1: float
    x_d2: float
    x_d3: float


class Diagnostics(NamedTuple):
    u_hat: float  # equivalent control, V
    d_hat: float  # fuzzy estimate of d(u_hat), V
    e: float  # combined tracking error, m/s^2
    saturated: bool  # the command hit +-u_limit_v


def initial_state(params: ControllerParams) -> ControllerState:
    """All rule outputs zero: the firmware starts knowing nothing of the dead-zone."""
    return ControllerState((0.0,) * len(params.centres_v))


def step(params: ControllerParams, state: ControllerState, y: Sensors,
         r: Reference) -> tuple[float, ControllerState, Diagnostics]:
    m = params.model
    c0 = params.c0
    c1 = params.c1
    ex = y.x - r.x_d
    ev = y.x_dot - r.x_d1
    ea = y.x_ddot - r.x_d2
    e = ea + c1 * ev + c0 * ex

    numerator = m.a0 * y.x + m.a1 * y.x_dot + m.a2 * y.x_ddot + r.x_d3 - c1 * ea - c0 * ev
    sign_u = 1.0 if numerator > 0.0 else (-1.0 if numerator < 0.0 else 0.0)
    b = m.input_gain(m.load_pressure(y.x, y.x_dot, y.x_ddot), sign_u)
    u_hat = numerator / b

    rules = state.d_hat_rules
    if params.compensation:
        i, w_lo, w_hi = active_rules(params.centres_v, u_hat)
        d_hat = rules[i] * w_lo + rules[i + 1] * w_hi
        # Only the two firing rules move; Euler step of D_hat' = -phi e Psi(u_hat).
        gain = params.phi * e * params.sample_period_s
        new_rules = list(rules)
        new_rules[i] -= gain * w_lo
        new_rules[i + 1] -= gain * w_hi
        state = ControllerState(tuple(new_rules))
    else:
        d_hat = 0.0

    u = u_hat + d_hat - params.kappa * e
    limit = params.u_limit_v
    saturated = u > limit or u < -limit
    if saturated:
        u = limit if u > 0.0 else -limit
    return u, state, Diagnostics(u_hat, d_hat, e, saturated)
