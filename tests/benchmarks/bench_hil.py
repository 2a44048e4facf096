"""HIL loop over the bus: real-time deadline misses, latency and CPU; lockstep speed beside the raw RTT.

    python tests/benchmarks/bench_hil.py [--realtime-s 60] [--realtime-runs 2] [--trigger sample|timer|both]
                                         [--rehearsal-ab] [--lockstep-runs 3] [--fifo]

Runs, in one go and on the same default bus (udp_multicast, interface-local group, fresh ports):
  1. real-time `hil demo` runs of --realtime-s seconds: deadline misses (all, and those in host
     stalls), sensor-to-command latency p50/p99/max (from the sample's instant to the command's
     receive timestamp), the sample's age when the controller took it, the command interval's
     jitter, each node's CPU. ``--trigger both`` alternates the sample-triggered and the
     time-triggered controller run by run; ``--rehearsal-ab`` alternates the rehearsal on and off;
  2. the whole `hil demo --lockstep` command of the 130 s scenario, start-up included, timed from
     outside, and the loop alone (simulated seconds per wall second);
  3. the raw ping-pong round trip of the same bus, busy-polling as lockstep does.
Host noise (a spin loop's gaps) is measured before and after. Not a test: figures depend on the
machine and its stalls. The last line is one JSON object. The telemetry's cost is measured by
bench_hil_telemetry.py.
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
import time

from hilbench import demo, host_noise, median, print_noise, rtt, us


def cpu(rep: dict) -> float:
    return rep["cpu_s"]["user"] + rep["cpu_s"]["system"]


def realtime_run(args, run: int, trigger: str, rehearse: bool, pin: bool) -> dict:
    """One real-time demo; prints its figures, returns the main ones."""
    flag = [] if rehearse else ["--no-rehearse"]
    rep = demo(args.realtime_s, False, args.fifo, plant_args=flag, controller_args=["--trigger", trigger, *flag],
               pin=pin)
    p, c = rep["plant"], rep["controller"]
    periods = p["control_periods"]
    lat, age, jit = p["latency_s"], c["sample_age_s"], p["command_interval_jitter_s"]
    label = f"{trigger}-triggered" + ("" if rehearse else ", no rehearsal") + (", pinned" if pin else "")
    print(f"real time {args.realtime_s:g} s, run {run + 1} ({label}{', SCHED_FIFO' if args.fifo else ''}):")
    print(f"  deadline misses {p['deadline_misses']} of {periods} ({p['deadline_miss_percent']:.3f} %), "
          f"{p['deadline_misses_in_stalls']} in host stalls of the plant (steps skipped {p['skipped_steps']})")
    print(f"  latency p50 {us(lat['p50'])} p99 {us(lat['p99'])} max {us(lat['max'])}; over the "
          f"{p['latency_budget_s'] * 1e3:g} ms budget {p['commands_over_budget']}; sample age at use p50 "
          f"{us(age['p50'])} p99 {us(age['p99'])}; command interval jitter p50 {us(jit['p50'])} p99 {us(jit['p99'])}")
    print(f"  CPU: plant {cpu(p):.1f} s, controller {cpu(c):.1f} s; work per step p50 plant {us(p['work_s']['p50'])}, "
          f"controller {us(c['work_s']['p50'])}; controller stale periods {c['stale_periods']}, "
          f"skipped {c['skipped_periods']}, overruns {c['loop_overruns']}")
    return {"trigger": trigger, "rehearse": rehearse, "pin": pin, "deadline_miss_percent": p["deadline_miss_percent"],
            "deadline_misses": p["deadline_misses"], "in_stalls": p["deadline_misses_in_stalls"],
            "control_periods": periods,
            "latency_p50_s": lat["p50"], "latency_p99_s": lat["p99"], "latency_max_s": lat["max"],
            "sample_age_p50_s": age["p50"], "plant_cpu_s": cpu(p), "controller_cpu_s": cpu(c)}


def summarize(runs: list[dict]) -> None:
    key = lambda r: (r["trigger"], r["rehearse"], r["pin"])  # noqa: E731
    for (trigger, rehearse, pin), group in itertools.groupby(sorted(runs, key=key), key=key):
        g = list(group)
        pct = [r["deadline_miss_percent"] for r in g]
        outside = [100 * (r["deadline_misses"] - r["in_stalls"]) / r["control_periods"] for r in g]
        print(f"{trigger}-triggered{'' if rehearse else ', no rehearsal'}{', pinned' if pin else ''}, {len(g)} runs: "
              f"misses median {median(pct):.3f} % ({min(pct):.3f} to {max(pct):.3f} %; outside host stalls median "
              f"{median(outside):.3f} %), latency p50 median "
              f"{us(median([r['latency_p50_s'] for r in g]))}, p99 median {us(median([r['latency_p99_s'] for r in g]))}"
              f" ({us(min(r['latency_p99_s'] for r in g))} to {us(max(r['latency_p99_s'] for r in g))}), plant CPU "
              f"median {median([r['plant_cpu_s'] for r in g]):.1f} s, controller "
              f"{median([r['controller_cpu_s'] for r in g]):.1f} s")


def whole_lockstep_command(duration: float) -> float:
    """Wall seconds of `hil demo --lockstep --rerun off`, start-up and shutdown included."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "hil", "demo", "--lockstep", "--rerun", "off", "--duration", repr(duration)],
                   check=True, capture_output=True)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realtime-s", type=float, default=60.0)
    ap.add_argument("--realtime-runs", type=int, default=2, help="real-time runs of each kind, alternating")
    ap.add_argument("--trigger", choices=("sample", "timer", "both"), default="both")
    ap.add_argument("--rehearsal-ab", action="store_true", help="alternate runs with the rehearsal on and off")
    ap.add_argument("--pin-ab", action="store_true", help="alternate runs pinned (hil demo --pin) and not")
    ap.add_argument("--lockstep-s", type=float, default=130.0)
    ap.add_argument("--lockstep-runs", type=int, default=3)
    ap.add_argument("--rtt-n", type=int, default=4000)
    ap.add_argument("--fifo", action="store_true", help="SCHED_FIFO in both nodes (real-time runs)")
    args = ap.parse_args()
    result = {"host_noise_before": host_noise()}
    print_noise("before", result["host_noise_before"])

    triggers = ("sample", "timer") if args.trigger == "both" else (args.trigger,)
    rehearsals = (True, False) if args.rehearsal_ab else (True,)
    pins = (False, True) if args.pin_ab else (False,)
    kinds = [(t, r, p) for t in triggers for r in rehearsals for p in pins]
    runs = [realtime_run(args, i, t, r, p) for i, (t, r, p) in enumerate(kinds * args.realtime_runs)]
    if runs:
        summarize(runs)
    result["realtime"] = runs

    walls, loops = [], []
    for i in range(args.lockstep_runs):
        wall = whole_lockstep_command(args.lockstep_s)
        p = demo(min(args.lockstep_s, 60.0), True, False)["plant"]
        walls.append(wall)
        loops.append(p["sim_time_s"] / p["loop_wall_s"])
        print(f"lockstep run {i + 1}: the whole `hil demo --lockstep` of {args.lockstep_s:g} s took {wall:.2f} s "
              f"({args.lockstep_s / wall:.1f}x real time); its loop alone {loops[-1]:.1f}x "
              f"(step p50 {us(p['lockstep_step_s']['p50'])})")
    if walls:
        print(f"lockstep, {len(walls)} runs: whole command median {args.lockstep_s / median(walls):.1f}x real time "
              f"({args.lockstep_s / max(walls):.1f}x to {args.lockstep_s / min(walls):.1f}x), loop median "
              f"{median(loops):.1f}x")
        result["lockstep"] = {"whole_command_factors": [args.lockstep_s / w for w in walls], "loop_factors": loops}
    raw = rtt(args.rtt_n, True)
    print(f"raw round trip of the same bus, busy-polling: p50 {raw['p50_us']:.0f} us p99 {raw['p99_us']:.0f} us")
    result["raw_rtt_poll"] = raw
    result["host_noise_after"] = host_noise()
    print_noise("after", result["host_noise_after"])
    print(json.dumps(result))


if __name__ == "__main__":
    main()
