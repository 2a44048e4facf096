"""In-process lockstep run: plant and firmware in one loop, as fast as the CPU allows.

Deterministic: the same scenario always gives the same record, bit for bit. This is the reference
the bus-level runs are compared with, and the quickest way to study the control law.
"""

from __future__ import annotations

from collections.abc import Callable

from firmware_sim.control_law import Reference, Sensors
from firmware_sim.laws import get_law

from .plant.model import Plant, PlantState
from .record import COLUMN_NAMES, RowLog, RunRecord
from .scenario import Scenario

# A progress callback gets (steps done, steps total); it is called every PROGRESS_EVERY steps.
PROGRESS_EVERY = 400


def run_label(scenario: Scenario, law: str) -> str:
    return scenario.name if law == "fuzzy" else f"{scenario.name} ({law})"


def run_in_process(scenario: Scenario, duration_s: float | None = None, *, law: str | None = None,
                   progress: Callable[[int, int], None] | None = None, on_step=None) -> RunRecord:
    """Run the scenario with its law, or ``law``; one record row per control step.

    ``on_step(k, row)``, if given, sees every row as it is produced (telemetry). The row's x, x'
    and x'' are the true ones; the law sees the sensors' readings (:mod:`hil.plant.sensors`).
    """
    spec = scenario.spec
    duration = spec.run.duration_s if duration_s is None else duration_s
    params = scenario.controller_params(law)
    control = get_law(params.law)
    plant = Plant(scenario.plant_params, scenario.supply_profile(), scenario.plant_dt,
                  PlantState(spec.initial.x_m, spec.initial.x_dot_m_s, spec.initial.load_pressure_pa))
    sensor_model = scenario.sensor_model()
    reader = sensor_model.reader(scenario.plant_dt) if sensor_model is not None else None
    trajectory = scenario.trajectory()
    substeps = scenario.steps_per_control
    dt = scenario.control_dt
    n = int(round(duration / dt))
    state = control.initial_state(params)
    step = control.step
    supply = plant.supply
    rows = RowLog(COLUMN_NAMES)
    append = rows.append
    reading = reader.read(0, plant.sensors()) if reader is not None else None
    for k in range(n):
        t = k * dt
        x, v, a = plant.sensors()
        p_load = plant.p_load
        ref = trajectory.sample(t)
        y = Sensors(x, v, a) if reader is None else Sensors(*reading)
        u, state, diag = step(params, state, y, Reference(*ref))
        if reader is None:
            plant.advance(u, substeps)
        else:  # the sensors see every plant step (their lag runs at the plant rate)
            for _ in range(substeps):
                plant.advance(u, 1)
                reading = reader.read(plant.steps, plant.sensors())
        row = (t, x, ref[0], u, diag.d_hat, plant.d_applied, diag.u_hat, diag.e, v, a, supply(t), p_load)
        append(row)
        if on_step is not None:
            on_step(k, row)
        if progress is not None and k % PROGRESS_EVERY == 0:
            progress(k, n)
    if progress is not None:
        progress(n, n)
    return RunRecord(rows.columns(), label=run_label(scenario, params.law))
