"""The batch simulator's parameter table: one row of floats per run, the columns named here.

A group of runs that share the step sizes, the run length and the number of fuzzy rules
is packed into one (N, NCOLS) float64 array, so a compiled kernel and the numpy kernel read the
same layout. :func:`pack` builds it from validated scenarios: every value comes from the same
:class:`hil.scenario.Scenario` methods the scalar path uses.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from firmware_sim.laws import LAW_NAMES

from ..plant.sensors import lag_factor
from ..plant.supply import ConstantSupply

_NAMES = (
    "law",  # LAW_CODE
    # plant (hil.plant.model.Plant's coefficients)
    "area", "damping", "stiffness", "leak", "inv_m", "comp", "flow_gain", "dl", "dr",
    # supply: kind 0 constant, 1 sinusoidal
    "sup_kind", "sup_p0", "sup_amp", "sup_w",
    # the controller's nominal model and gains
    "a0", "a1", "a2", "bps", "ps_nom", "mass", "cdamp", "cstiff", "carea", "min_drop", "c0", "c1", "kappa", "phi",
    "u_limit", "inv_dl", "inv_dr", "kp", "ki", "kd", "kv", "ka", "i_limit",
    # reference: kind 0 sine, 1 constant
    "tr_kind", "tr_amp", "tr_w", "tr_phase", "tr_off", "tr_pos",
    # initial state, the metrics' period
    "x0", "v0", "pl0", "period",
    # sensors, per signal x, x', x'': noise sd, bias, resolution, lag factor; 1.0 when all ideal
    "sd0", "bias0", "res0", "alpha0", "sd1", "bias1", "res1", "alpha1", "sd2", "bias2", "res2", "alpha2", "ideal",
)
#: the column of each parameter: an IntEnum, so that a compiled kernel reads it as a constant
Col = IntEnum("Col", _NAMES, start=0)
COL = {name: int(Col[name]) for name in _NAMES}
NCOLS = len(_NAMES)
LAW_CODE = {name: i for i, name in enumerate(LAW_NAMES)}  # fuzzy 0, nocomp 1, inverse 2, pid 3

# metrics accumulated per run
#: the column of each accumulator in a run's metrics row (an IntEnum: a constant in the kernels)
Metric = IntEnum("Metric", ("SUM2_1", "N_1", "MAX_1", "SUM2_2", "N_2", "MAX_2", "UMIN", "UMAX", "NSAT", "ROWS",
                            "DIVERGED", "DIVERGED_AT"), start=0)
NMETRICS = len(Metric)
# |d_hat - d| where |u| > 1.5 V in the second period, as a log histogram (median within 1 %)
HIST_BINS = 1024
HIST_LO, HIST_HI = 1e-7, 10.0  # V; bin 0 holds [0, HIST_LO): reported as 0
ESTIMATE_MIN_ABS_U_V = 1.5
#: a run whose position leaves +-DIVERGED_X_M (or is not finite) has diverged: it stops there
DIVERGED_X_M = 10.0
TRACE_COLUMNS = ("t", "x", "x_d", "u", "d_hat", "d", "u_hat", "e", "x_dot", "x_ddot", "p_s", "p_l")


@dataclass(frozen=True)
class Group:
    """Runs that one kernel call can take together (any mix of laws)."""

    plant_dt: float
    control_dt: float
    substeps: int
    n_control: int
    table: np.ndarray  # (N, NCOLS)
    centres: np.ndarray  # (N, R)
    seeds: np.ndarray  # (N,) uint64

    @property
    def key(self):
        return (self.plant_dt, self.control_dt, self.substeps, self.n_control, self.centres.shape[1])


def group_key(scenario, duration_s: float | None) -> tuple:
    """Runs of one key share a chunk: the same grids, length and number of fuzzy rules (any law)."""
    spec = scenario.spec
    duration = spec.run.duration_s if duration_s is None else duration_s
    n = int(round(duration / scenario.control_dt))
    return (scenario.plant_dt, scenario.control_dt, scenario.steps_per_control, n,
            len(spec.controller.fuzzy_centres_v))


def row(scenario, law: str) -> tuple[np.ndarray, tuple[float, ...], int]:
    """One run's table row, fuzzy centres and sensor seed."""
    r = np.zeros(NCOLS)
    r[COL["law"]] = LAW_CODE[law]
    p = scenario.plant_params
    from ..plant.model import AT_REST, Plant  # the plant's own coefficients, computed once by it

    plant = Plant(p, ConstantSupply(p.supply_pressure_pa), scenario.plant_dt, AT_REST)
    for name, value in (("area", plant._area), ("damping", plant._damping), ("stiffness", plant._stiffness),
                        ("leak", plant._leak), ("inv_m", plant._inv_mass), ("comp", plant._compliance),
                        ("flow_gain", plant._flow_gain), ("dl", p.dead_zone_left_v), ("dr", p.dead_zone_right_v)):
        r[COL[name]] = value
    sup = scenario.spec.supply
    r[COL["sup_kind"]] = 0.0 if sup.profile == "constant" else 1.0
    r[COL["sup_p0"]], r[COL["sup_amp"]], r[COL["sup_w"]] = sup.pressure_pa, sup.amplitude, sup.angular_frequency_rad_s
    c = scenario.controller_params(law)
    m = c.model
    for name, value in (("a0", m.a0), ("a1", m.a1), ("a2", m.a2), ("bps", m.b_per_sqrt_pa),
                        ("ps_nom", m.supply_pressure_pa), ("mass", m.mass_kg), ("cdamp", m.damping_n_s_m),
                        ("cstiff", m.stiffness_n_m), ("carea", m.piston_area_m2),
                        ("min_drop", m.min_pressure_drop_fraction), ("c0", c.c0), ("c1", c.c1),
                        ("kappa", c.kappa), ("phi", c.phi), ("u_limit", c.u_limit_v),
                        ("kp", c.pid.kp_v_m), ("ki", c.pid.ki_v_m_s), ("kd", c.pid.kd_v_s_m),
                        ("kv", c.pid.kv_v_s_m), ("ka", c.pid.ka_v_s2_m), ("i_limit", c.pid.integral_limit_v)):
        r[COL[name]] = value
    if c.dead_zone_v is not None:
        r[COL["inv_dl"]], r[COL["inv_dr"]] = c.dead_zone_v
    tr = scenario.spec.trajectory
    r[COL["tr_kind"]] = 0.0 if tr.kind == "sine" else 1.0
    for name, value in (("tr_amp", tr.amplitude_m), ("tr_w", tr.angular_frequency_rad_s), ("tr_phase", tr.phase_rad),
                        ("tr_off", tr.offset_m), ("tr_pos", tr.position_m)):
        r[COL[name]] = value
    ini = scenario.spec.initial
    r[COL["x0"]], r[COL["v0"]], r[COL["pl0"]] = ini.x_m, ini.x_dot_m_s, ini.load_pressure_pa
    period = scenario.trajectory().period_s
    r[COL["period"]] = np.nan if period is None else period  # nan: the two halves of the run
    model = scenario.sensor_model()
    r[COL["ideal"]] = 1.0 if model is None else 0.0
    r[COL["alpha0"]] = r[COL["alpha1"]] = r[COL["alpha2"]] = 1.0  # no lag
    seed = 0
    if model is not None:
        seed = model.seed
        for i, ch in enumerate(model.channels):
            r[COL[f"sd{i}"]], r[COL[f"bias{i}"]], r[COL[f"res{i}"]] = ch.noise_sd, ch.bias, ch.resolution
            r[COL[f"alpha{i}"]] = lag_factor(ch.lag_s, scenario.plant_dt)
    return r, tuple(c.centres_v), seed
