"""Physical parameters of the electrohydraulic servo (cylinder, valve, load).

Defaults are the paper's simulation values (Bessa, Dutra, Kreuzer, section "Simulation results")
plus the values NOTES.md pins where the paper is silent (valve gain ``k_v``).
All quantities are SI: m, s, kg, N, Pa, V.

The plant integrates the physical equations directly; the lumped coefficients a0, a1, a2 and b of
the paper's third-order model belong to the controller's nominal model
(:mod:`firmware_sim.model`), which is where they are computed.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PlantParams:
    supply_pressure_pa: float = 7.0e6  # P_s, nominal supply pressure
    fluid_density_kg_m3: float = 850.0  # rho
    discharge_coefficient: float = 0.6  # C_d
    orifice_area_gradient_m: float = 2.5e-2  # w
    piston_area_m2: float = 3.0e-4  # A_p (symmetrical cylinder: A_1 = A_2)
    leakage_coefficient_m3_s_pa: float = 2.0e-12  # C_tp, total leakage; the flow leaks as C_tp * P_L
    bulk_modulus_pa: float = 700.0e6  # beta_e
    total_volume_m3: float = 6.0e-5  # V_t, volume under compression in both chambers
    total_mass_kg: float = 250.0  # M_t, piston plus load referred to the piston
    viscous_damping_n_s_m: float = 100.0  # B_p
    load_stiffness_n_m: float = 75.0  # K
    valve_gain_m_v: float = 1.0e-5  # k_v: not given by the paper; 1e-5 keeps b*kappa*T < 2 at 400 Hz
    dead_zone_left_v: float = -1.1  # delta_l
    dead_zone_right_v: float = 0.9  # delta_r
