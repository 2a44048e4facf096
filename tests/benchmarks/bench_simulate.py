"""Speed of the in-process run: how many times faster than real time a 130 s paper run goes.

    python tests/benchmarks/bench_simulate.py [--repeat N]

Prints the distribution over N repeats (the machine stalls now and then, so one number is not enough)
and, side by side in the same run, the split between plant physics and firmware.
"""

from __future__ import annotations

import argparse
import statistics
import time

from firmware_sim.control_law import Reference, Sensors, initial_state, step
from hil.plant.model import Plant
from hil.scenario import load_scenario
from hil.simulate import run_in_process


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--scenario", default="paper-constant")
    args = ap.parse_args()
    s = load_scenario(args.scenario)
    duration = s.spec.run.duration_s
    walls = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        run_in_process(s)
        walls.append(time.perf_counter() - t0)
    speed = sorted(duration / w for w in walls)
    print(f"{args.scenario}: {duration:.0f} s simulated, {args.repeat} runs")
    print(f"  wall time   min {min(walls):.3f} s  median {statistics.median(walls):.3f} s  max {max(walls):.3f} s")
    print(f"  real-time factor  median {statistics.median(speed):.0f}x  worst {speed[0]:.0f}x  best {speed[-1]:.0f}x")

    # Where the time goes: plant alone, firmware alone, same number of calls.
    n = round(duration / s.control_dt)
    plant = Plant(s.plant_params, s.supply_profile(), s.plant_dt)
    t0 = time.perf_counter()
    for _ in range(n):
        plant.advance(1.5, s.steps_per_control)
    t_plant = time.perf_counter() - t0
    p = s.controller_params()
    st = initial_state(p)
    y, r = Sensors(0.01, 0.04, 0.0), Reference(0.0, 0.05, 0.0, 0.0)
    t0 = time.perf_counter()
    for _ in range(n):
        _, st, _ = step(p, st, y, r)
    t_fw = time.perf_counter() - t0
    print(f"  plant RK4 {1e6 * t_plant / n:.2f} us per control period ({s.steps_per_control} steps), "
          f"firmware {1e6 * t_fw / n:.2f} us per step, rest (record, reference) "
          f"{1e6 * (statistics.median(walls) - t_plant - t_fw) / n:.2f} us")
    print(f"RESULT realtime_factor_median={statistics.median(speed):.1f}")


if __name__ == "__main__":
    main()
