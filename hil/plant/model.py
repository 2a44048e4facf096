"""The nonlinear electrohydraulic servo: valve with dead-zone, cylinder, mass-spring-damper load.

States: position x, velocity x', load pressure P_L.

    M_t x'' = A_p P_L - B_p x' - K x                                   eq. (mov)
    (V_t / 4 beta_e) P_L' = Q_L - A_p x' - C_tp P_L                    eq. (cont), leakage C_tp P_L
    Q_L = C_d w x_sp sqrt((P_s - sgn(x_sp) P_L) / rho)                 eq. (fluxo)
    x_sp = k_v (u - d(u))                                              eq. (dzone2), (dzone3)

Integrated by fixed-step RK4 with the valve voltage held over the step (zero-order hold); a step in
which the voltage changes is integrated in pieces, one RK4 step per piece (:meth:`Plant.advance_split`). The
square root is taken of max(P_s - sgn(x_sp) P_L, 0): when the load pressure reaches the supply
pressure in the direction of flow the valve simply passes no flow, never a NaN or complex value.
The hot path uses plain floats: for three states they are several times faster than numpy.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

from .params import PlantParams
from .supply import ConstantSupply


class PlantState(NamedTuple):
    x: float  # m
    x_dot: float  # m/s
    p_load: float  # Pa


AT_REST = PlantState(0.0, 0.0, 0.0)


def dead_zone_d(u: float, delta_l: float, delta_r: float) -> float:
    """d(u) of eq. (dzone3): the part of u the dead-zone swallows, so that x_sp = k_v (u - d(u))."""
    if u <= delta_l:
        return delta_l
    if u >= delta_r:
        return delta_r
    return u


def rk4_step(area: float, damping: float, stiffness: float, leak: float, inv_m: float, comp: float,
             g: float, s: float, x: float, v: float, pl: float, ps0: float, psm: float, ps1: float,
             dt: float) -> tuple[float, float, float]:
    """One RK4 step of length dt of (x, x', P_L), the valve at flow gain g and opening sign s, the
    supply pressure ps0, psm, ps1 at the step's start, middle and end. Plain floats: the scalar
    plant calls it, and the batch simulator compiles the same source (hil.batch)."""
    h = 0.5 * dt
    # k1
    d = ps0 - s * pl
    q = g * math.sqrt(d) if d > 0.0 else 0.0
    k1v = (area * pl - damping * v - stiffness * x) * inv_m
    k1p = comp * (q - area * v - leak * pl)
    # k2
    x2 = x + h * v
    v2 = v + h * k1v
    p2 = pl + h * k1p
    d = psm - s * p2
    q = g * math.sqrt(d) if d > 0.0 else 0.0
    k2v = (area * p2 - damping * v2 - stiffness * x2) * inv_m
    k2p = comp * (q - area * v2 - leak * p2)
    # k3
    x3 = x + h * v2
    v3 = v + h * k2v
    p3 = pl + h * k2p
    d = psm - s * p3
    q = g * math.sqrt(d) if d > 0.0 else 0.0
    k3v = (area * p3 - damping * v3 - stiffness * x3) * inv_m
    k3p = comp * (q - area * v3 - leak * p3)
    # k4
    x4 = x + dt * v3
    v4 = v + dt * k3v
    p4 = pl + dt * k3p
    d = ps1 - s * p4
    q = g * math.sqrt(d) if d > 0.0 else 0.0
    k4v = (area * p4 - damping * v4 - stiffness * x4) * inv_m
    k4p = comp * (q - area * v4 - leak * p4)
    return (x + dt * (v + 2.0 * v2 + 2.0 * v3 + v4) / 6.0,
            v + dt * (k1v + 2.0 * k2v + 2.0 * k3v + k4v) / 6.0,
            pl + dt * (k1p + 2.0 * k2p + 2.0 * k3p + k4p) / 6.0)


def valve_flow(flow_gain: float, delta_l: float, delta_r: float, u: float) -> tuple[float, float]:
    """Flow gain times the valve opening, and the opening's sign, at voltage u."""
    opening = u - dead_zone_d(u, delta_l, delta_r)  # x_sp / k_v
    return flow_gain * opening, (1.0 if opening > 0.0 else (-1.0 if opening < 0.0 else 0.0))


class Plant:
    """The plant emulator's physics. ``advance(u, n)`` integrates n steps of ``dt`` with u held."""

    def __init__(self, params: PlantParams, supply: Callable[[float], float], dt: float,
                 initial: PlantState = AT_REST, t0: float = 0.0) -> None:
        self.params = params
        self.supply = supply
        self.dt = dt
        self.t0 = t0
        self.steps = 0  # time is t0 + steps * dt, exact on the step grid (no accumulated rounding)
        self.x, self.x_dot, self.p_load = initial
        self.u = 0.0  # the voltage applied over the last step
        self.d_applied = 0.0  # the true d(u) at that voltage (telemetry only)
        p = params
        self._inv_mass = 1.0 / p.total_mass_kg
        self._area = p.piston_area_m2
        self._damping = p.viscous_damping_n_s_m
        self._stiffness = p.load_stiffness_n_m
        self._leak = p.leakage_coefficient_m3_s_pa
        self._compliance = 4.0 * p.bulk_modulus_pa / p.total_volume_m3  # 4 beta_e / V_t
        # Q_L = flow_gain * (u - d(u)) * sqrt(P_s - sgn P_L)
        self._constant_ps = supply.pressure_pa if isinstance(supply, ConstantSupply) else None
        self._flow_gain = (p.discharge_coefficient * p.orifice_area_gradient_m * p.valve_gain_m_v
                           / math.sqrt(p.fluid_density_kg_m3))

    @property
    def t(self) -> float:
        return self.t0 + self.steps * self.dt

    @property
    def state(self) -> PlantState:
        return PlantState(self.x, self.x_dot, self.p_load)

    def dead_zone(self, u: float) -> float:
        return dead_zone_d(u, self.params.dead_zone_left_v, self.params.dead_zone_right_v)

    def acceleration(self) -> float:
        """x'' from the force balance, as an accelerometer (or a differentiated encoder) reports it."""
        return (self._area * self.p_load - self._damping * self.x_dot - self._stiffness * self.x) * self._inv_mass

    def sensors(self) -> tuple[float, float, float]:
        """(x, x', x'') at the current time."""
        return self.x, self.x_dot, self.acceleration()

    def _flow(self, u: float) -> tuple[float, float]:
        p = self.params
        return valve_flow(self._flow_gain, p.dead_zone_left_v, p.dead_zone_right_v, u)

    def _rk4(self, g: float, s: float, x: float, v: float, pl: float, t: float, dt: float):
        """One RK4 step of length dt from time t with the valve at (g, s) (see :meth:`_flow`)."""
        supply = self.supply
        return rk4_step(self._area, self._damping, self._stiffness, self._leak, self._inv_mass, self._compliance,
                        g, s, x, v, pl, supply(t), supply(t + 0.5 * dt), supply(t + dt), dt)

    def advance(self, u: float, n: int = 1) -> None:
        """Integrate n RK4 steps of dt with the valve voltage u held constant (zero-order hold)."""
        self.u = u
        self.d_applied = self.dead_zone(u)
        g, s = self._flow(u)
        dt, t0, k = self.dt, self.t0, self.steps
        x, v, pl = self.x, self.x_dot, self.p_load
        supply = self.supply
        area, damping, stiffness, leak, inv_m, comp = (self._area, self._damping, self._stiffness, self._leak,
                                                       self._inv_mass, self._compliance)
        ps = self._constant_ps
        if ps is not None:  # a constant supply: the same values, without three calls a step
            for _ in range(n):
                x, v, pl = rk4_step(area, damping, stiffness, leak, inv_m, comp, g, s, x, v, pl, ps, ps, ps, dt)
        else:
            h = 0.5 * dt
            for j in range(k, k + n):
                t = t0 + j * dt
                x, v, pl = rk4_step(area, damping, stiffness, leak, inv_m, comp, g, s, x, v, pl,
                                    supply(t), supply(t + h), supply(t + dt), dt)
        self.x, self.x_dot, self.p_load = x, v, pl
        self.steps = k + n

    def advance_split(self, segments: list[tuple[float, float]]) -> None:
        """Integrate one step of dt in pieces: ``segments`` are ``(u, duration)`` in time order,
        the durations summing to dt; each piece is one RK4 step of its own length with its u held.

        This is how a command that arrives inside a step takes effect at its instant. One piece
        is exactly :meth:`advance` ``(u, 1)``.
        """
        if len(segments) == 1:
            self.advance(segments[0][0], 1)
            return
        x, v, pl = self.x, self.x_dot, self.p_load
        t = self.t
        u = 0.0
        for u, tau in segments:
            if tau > 0.0:
                g, s = self._flow(u)
                x, v, pl = self._rk4(g, s, x, v, pl, t, tau)
                t += tau
        self.x, self.x_dot, self.p_load = x, v, pl
        self.u = u
        self.d_applied = self.dead_zone(u)
        self.steps += 1

