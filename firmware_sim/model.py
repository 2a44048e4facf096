"""The controller's nominal model of the servo: x''' = -a^T x + b u - b d(u)  (paper eq. "modelo").

This is what the firmware knows of the plant: catalogue values and the nominal supply pressure.
It never knows the dead-zone, the true (possibly varying) supply pressure or d(u).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class NominalModel:
    a0: float  # 1/s^3
    a1: float  # 1/s^2
    a2: float  # 1/s
    b_per_sqrt_pa: float  # b = b_per_sqrt_pa * sqrt(P_s - sgn(u) P_L), in m/(s^3 V sqrt(Pa))
    supply_pressure_pa: float  # nominal P_s
    mass_kg: float  # M_t, K, B_p, A_p: to estimate P_L from the force balance
    damping_n_s_m: float
    stiffness_n_m: float
    piston_area_m2: float
    # b needs P_s - sgn(u) P_L > 0. Near the limit the estimate of P_L is noisy, so the pressure
    # drop is floored at this fraction of P_s: b stays finite and positive, never NaN.
    min_pressure_drop_fraction: float = 0.01

    @classmethod
    def from_physical(
        cls,
        *,
        supply_pressure_pa: float,
        fluid_density_kg_m3: float,
        discharge_coefficient: float,
        orifice_area_gradient_m: float,
        piston_area_m2: float,
        leakage_coefficient_m3_s_pa: float,
        bulk_modulus_pa: float,
        total_volume_m3: float,
        total_mass_kg: float,
        viscous_damping_n_s_m: float,
        load_stiffness_n_m: float,
        valve_gain_m_v: float,
    ) -> NominalModel:
        """The coefficients as the paper defines them below eq. (modelo)."""
        f = 4.0 * bulk_modulus_pa / (total_volume_m3 * total_mass_kg)  # 4 beta_e / (V_t M_t)
        return cls(
            a0=f * leakage_coefficient_m3_s_pa * load_stiffness_n_m,
            a1=(load_stiffness_n_m / total_mass_kg + f * piston_area_m2**2
                + f * leakage_coefficient_m3_s_pa * viscous_damping_n_s_m),
            a2=(viscous_damping_n_s_m / total_mass_kg
                + 4.0 * bulk_modulus_pa * leakage_coefficient_m3_s_pa / total_volume_m3),
            b_per_sqrt_pa=(f * piston_area_m2 * discharge_coefficient * orifice_area_gradient_m
                           * valve_gain_m_v / math.sqrt(fluid_density_kg_m3)),
            supply_pressure_pa=supply_pressure_pa,
            mass_kg=total_mass_kg,
            damping_n_s_m=viscous_damping_n_s_m,
            stiffness_n_m=load_stiffness_n_m,
            piston_area_m2=piston_area_m2,
        )

    def load_pressure(self, x: float, x_dot: float, x_ddot: float) -> float:
        """P_L from the force balance M x'' + B x' + K x = A_p P_L."""
        return (self.mass_kg * x_ddot + self.damping_n_s_m * x_dot + self.stiffness_n_m * x) / self.piston_area_m2

    def input_gain(self, load_pressure_pa: float, sign_u: float) -> float:
        """b at a load pressure, for the sign of the valve opening, with the nominal P_s."""
        ps = self.supply_pressure_pa
        drop = max(ps - sign_u * load_pressure_pa, self.min_pressure_drop_fraction * ps)
        return self.b_per_sqrt_pa * math.sqrt(drop)
