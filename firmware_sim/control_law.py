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

The baseline laws (``nocomp``, ``inverse``, ``pid``) share this module's types and signature;
:mod:`firmware_sim.laws` names them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

from .fuzzy import PAPER_CENTRES_V, active_rules
from .model import NominalModel


@dataclass(frozen=True)
class PidGains:
    """The ``pid`` law's gains (firmware_sim.laws): tuned once for the nominal plant (docs/simulation.md)."""

    kp_v_m: float = 1200.0  # on the position error x_d - x: half the gain at which the loop starts to ring
    ki_v_m_s: float = 16000.0  # on its integral: kp / Ti, Ti = 4 / (loop crossover, 0.0454 kp rad/s)
    kd_v_s_m: float = 8.0  # on the velocity error x_d' - x': the calmest command at that kp and ki
    kv_v_s_m: float = 22.0  # velocity feedforward: 1 / (the valve's no-load velocity gain, 0.0454 m/s per V)
    ka_v_s2_m: float = 0.0  # acceleration feedforward (the paper's x_d'' is at most 5 mm/s^2)
    integral_limit_v: float = 2.0  # the integral term is held within +-this (anti-windup)


@dataclass(frozen=True)
class ControllerParams:
    model: NominalModel
    lambda_rad_s: float = 8.0  # error dynamics p^2 + c1 p + c0 with a double root at -lambda
    kappa: float = 1.0  # gain on the combined error e, in V per m/s^2
    phi: float = 0.5  # adaptation rate of the fuzzy rule outputs
    centres_v: tuple[float, ...] = PAPER_CENTRES_V
    sample_period_s: float = 1.0 / 400.0
    u_limit_v: float = 10.0  # the valve's input range is +-u_limit_v
    law: str = "fuzzy"  # one of firmware_sim.laws.LAWS
    # The true dead-zone (delta_l, delta_r): only the ``inverse`` law is given it, as an upper bound.
    dead_zone_v: tuple[float, float] | None = None
    pid: PidGains = PidGains()
    # Derived once, not per step: c = [c0, c1, 1] with p^2 + c1 p + c0 = (p + lambda)^2.
    c0: float = field(init=False)
    c1: float = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "c0", self.lambda_rad_s * self.lambda_rad_s)
        object.__setattr__(self, "c1", 2.0 * self.lambda_rad_s)


class ControllerState(NamedTuple):
    d_hat_rules: tuple[float, ...]  # D_hat, one output per fuzzy rule (the pid law: its integral)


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
    u_hat: float  # equivalent control, V (pid: the command before saturation)
    d_hat: float  # estimate of d(u_hat), V (0 where a law has none)
    e: float  # combined tracking error, m/s^2 (pid: the position error x - x_d, m)
    saturated: bool  # the command hit +-u_limit_v


def initial_state(params: ControllerParams) -> ControllerState:
    """All rule outputs zero: the firmware starts knowing nothing of the dead-zone."""
    return ControllerState((0.0,) * len(params.centres_v))


# -- The law's pieces as flat functions of floats: the scalar path calls them, and the batch
# -- simulator compiles the same source (hil.batch).

def sliding_terms(a0: float, a1: float, a2: float, b_per_sqrt_pa: float, ps: float, mass: float, damping: float,
                  stiffness: float, area: float, min_drop: float, c0: float, c1: float,
                  x: float, v: float, a: float, xd: float, xd1: float, xd2: float, xd3: float) -> tuple[float, float]:
    """The equivalent control u_hat and the combined error e, from the nominal model (b at the P_L
    of the force balance and sgn(u_hat); the pressure drop floored at ``min_drop`` P_s)."""
    ex = x - xd
    ev = v - xd1
    ea = a - xd2
    e = ea + c1 * ev + c0 * ex
    numerator = a0 * x + a1 * v + a2 * a + xd3 - c1 * ea - c0 * ev
    sign_u = 1.0 if numerator > 0.0 else (-1.0 if numerator < 0.0 else 0.0)
    p_load = (mass * a + damping * v + stiffness * x) / area
    drop = max(ps - sign_u * p_load, min_drop * ps)
    return numerator / (b_per_sqrt_pa * math.sqrt(drop)), e


def saturate(u: float, limit: float) -> float:
    if u > limit:
        return limit
    if u < -limit:
        return -limit
    return u


def exact_inverse_d(v: float, delta_l: float, delta_r: float) -> float:
    """What the exact dead-zone inverse adds to a wanted opening v: u = v + d, so that u - d(u) = v."""
    if v > 0.0:
        return delta_r
    if v < 0.0:
        return delta_l
    return 0.0


def pid_command(kp: float, ki: float, kd: float, kv: float, ka: float, i_limit: float, dt: float,
                integral: float, x: float, v: float, xd: float, xd1: float, xd2: float) -> tuple[float, float]:
    """The pid law's command before saturation, and its new integral term (V), Euler at dt."""
    ep = xd - x
    integral = integral + ki * ep * dt
    if integral > i_limit:
        integral = i_limit
    elif integral < -i_limit:
        integral = -i_limit
    return kp * ep + integral + kd * (xd1 - v) + kv * xd1 + ka * xd2, integral


def _sliding(params: ControllerParams, y: Sensors, r: Reference) -> tuple[float, float]:
    m = params.model
    return sliding_terms(m.a0, m.a1, m.a2, m.b_per_sqrt_pa, m.supply_pressure_pa, m.mass_kg, m.damping_n_s_m,
                         m.stiffness_n_m, m.piston_area_m2, m.min_pressure_drop_fraction, params.c0, params.c1,
                         y.x, y.x_dot, y.x_ddot, r.x_d, r.x_d1, r.x_d2, r.x_d3)


def _out(u: float, limit: float) -> tuple[float, bool]:
    return saturate(u, limit), (u > limit or u < -limit)


def step(params: ControllerParams, state: ControllerState, y: Sensors,
         r: Reference) -> tuple[float, ControllerState, Diagnostics]:
    """The paper's law (``fuzzy``)."""
    u_hat, e = _sliding(params, y, r)
    rules = state.d_hat_rules
    i, w_lo, w_hi = active_rules(params.centres_v, u_hat)
    d_hat = rules[i] * w_lo + rules[i + 1] * w_hi
    # Only the two firing rules move; Euler step of D_hat' = -phi e Psi(u_hat).
    gain = params.phi * e * params.sample_period_s
    new_rules = list(rules)
    new_rules[i] -= gain * w_lo
    new_rules[i + 1] -= gain * w_hi
    u, saturated = _out(u_hat + d_hat - params.kappa * e, params.u_limit_v)
    return u, ControllerState(tuple(new_rules)), Diagnostics(u_hat, d_hat, e, saturated)


def step_nocomp(params: ControllerParams, state: ControllerState, y: Sensors,
                r: Reference) -> tuple[float, ControllerState, Diagnostics]:
    """The same sliding law with d_hat = 0: what the dead-zone costs uncompensated."""
    u_hat, e = _sliding(params, y, r)
    u, saturated = _out(u_hat - params.kappa * e, params.u_limit_v)
    return u, state, Diagnostics(u_hat, 0.0, e, saturated)


def step_inverse(params: ControllerParams, state: ControllerState, y: Sensors,
                 r: Reference) -> tuple[float, ControllerState, Diagnostics]:
    """The sliding law through the exact inverse of the true dead-zone (``params.dead_zone_v``):
    the opening is exactly u_hat - kappa e. No real controller knows the dead-zone; this is the
    upper bound of what compensation can achieve."""
    u_hat, e = _sliding(params, y, r)
    want = u_hat - params.kappa * e
    d = exact_inverse_d(want, *params.dead_zone_v)
    u, saturated = _out(want + d, params.u_limit_v)
    return u, state, Diagnostics(u_hat, d, e, saturated)


def step_pid(params: ControllerParams, state: ControllerState, y: Sensors,
             r: Reference) -> tuple[float, ControllerState, Diagnostics]:
    """PID on position with velocity and acceleration feedforward (``params.pid``), the
    industrial default; its state is the integral term."""
    g = params.pid
    raw, integral = pid_command(g.kp_v_m, g.ki_v_m_s, g.kd_v_s_m, g.kv_v_s_m, g.ka_v_s2_m, g.integral_limit_v,
                                params.sample_period_s, state.d_hat_rules[0], y.x, y.x_dot, r.x_d, r.x_d1, r.x_d2)
    u, saturated = _out(raw, params.u_limit_v)
    return u, ControllerState((integral,)), Diagnostics(raw, 0.0, y.x - r.x_d, saturated)
