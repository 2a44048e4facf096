"""In-process lockstep run: plant and firmware in one loop, as fast as the CPU allows.

Deterministic: the same scenario always gives the same record, bit for bit. This is the reference
the bus-level runs are compared with, and the quickest way to study the control law.
"""

from __future__ import annotations

from collections.abc import Callable

from firmware_sim.control_law import Reference, Sensors, initial_state, step

from .plant.model import Plant, PlantState
from .record import RunRecord
from .scenario import Scenario

# A progress callback gets (steps done, steps total); it is called every PROGRESS_EVERY steps.
PROGRESS_EVERY = 400


def run_in_process(scenario: Scenario, duration_s: float | None = None, *, compensation: bool | None = None,
                   progress: Callable[[int, int], None] | None = None, on_step=None) -> RunRecord:
    """Run the scenario; one record row per control step.

    ``on_step(k, row)``, if given, sees every row as it is produced (telemetry).
    """
    spec = scenario.spec
    duration = spec.run.duration_s if duration_s is None else duration_s
    params = scenario.controller_params(compensation)
    plant = Plant(scenario.plant_params, scenario.supply_profile(), scenario.plant_dt,
                  PlantState(spec.initial.x_m, spec.initial.x_dot_m_s, spec.initial.load_pressure_pa))
    trajectory = scenario.trajectory()
    substeps = scenario.steps_per_control
    dt = scenario.control_dt
    n = int(round(duration / dt))
    state = initial_state(params)
    supply = plant.supply
    rows = []
    append = rows.append
    for k in range(n):
        t = k * dt
        x, v, a = plant.sensors()
        p_load = plant.p_load
        ref = trajectory.sample(t)
        u, state, diag = step(params, state, Sensors(x, v, a), Reference(*ref))
        plant.advance(u, substeps)
        row = (t, x, ref[0], u, diag.d_hat, plant.d_applied, diag.u_hat, diag.e, v, a, supply(t), p_load)
        append(row)
        if on_step is not None:
            on_step(k, row)
        if progress is not None and k % PROGRESS_EVERY == 0:
            progress(k, n)
    if progress is not None:
        progress(n, n)
    label = scenario.name + ("" if params.compensation else " (no compensation)")
    return RunRecord.from_rows(rows, label=label)
