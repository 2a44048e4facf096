"""What telemetry (saved to a file, as `hil demo --rerun save=`) costs the HIL loops.

    python tests/benchmarks/bench_hil_telemetry.py [--realtime-s 60] [--ab-runs 3] [--ab-window 3]
                                                   [--lockstep-s 30] [--lockstep-runs 3] [--pairs 0]
                                                   [--sink save|serve]

  1. lockstep runs with and without it, interleaved: the loop time per control step;
  2. real-time runs with telemetry on and off in alternate windows of the same run (the ab_windows observer):
     loop work per step and deadline misses of both kinds of window, so the host's drift from
     minute to minute (tens of percent here) cancels out; and the CPU of the telemetry threads;
  3. optionally (--pairs), pairs of whole real-time runs, one with telemetry and one without.
Not a test: figures depend on the machine and its stalls. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from ab_windows import ABWindows, neighbour_ratios
from hilbench import demo, host_noise, print_noise, us

HERE = Path(__file__).resolve().parent


def _pct(on: float, off: float) -> float:
    return 100 * (on / off - 1)


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else float("nan")


def telemetry_threads(rep: dict) -> tuple[float, float, float]:
    """CPU seconds of a node's loop thread, its telemetry flusher, and all other threads (Rerun's)."""
    th = rep["observer"]["threads_cpu_s"]
    loop = th.get("loop", 0.0)
    flusher = sum(v for k, v in th.items() if k.startswith("hil-telemetry"))
    return loop, flusher, sum(th.values()) - loop - flusher


# A host stall or slow phase of tens of ms makes a run of misses, one every period: counted one by
# one, a single such event outweighs everything else.
BURST_GAP_S = 0.05


def miss_bursts(details: list[dict], period_s: float, settle_s: float) -> dict[str, int]:
    """Bursts of deadline misses in the counted parts of on and off windows (ab_windows)."""
    windows = ABWindows(period_s, settle_s)
    out = {"on": 0, "off": 0}
    last = None
    for d in sorted(details, key=lambda d: d["t_s"]):
        on = windows.phase(int(round(d["t_s"] * 1e9)))
        if on is not None and (last is None or d["t_s"] - last > BURST_GAP_S):
            out["on" if on else "off"] += 1
        last = d["t_s"]
    return out


def ab_runs(args) -> dict:
    """Real-time runs with telemetry on and off in alternate windows of one run (ab_windows)."""
    per_run = {"plant": [], "controller": []}
    pooled = {k: {"on": [0.0, 0], "off": [0.0, 0]} for k in per_run}  # sum of work, steps
    misses = {"on": [0, 0, 0], "off": [0, 0, 0]}  # misses, of which in stalls, control periods
    kinds = {"on": {}, "off": {}}  # misses by kind (see hil.nodes.plant)
    bursts = {"on": 0, "off": 0}  # misses closer than BURST_GAP_S to the one before count once
    cpu = []
    neighbours = {"plant": [], "controller": []}  # each off window against the on windows around it
    for run in range(args.ab_runs):
        rep = demo(args.realtime_s, False, args.fifo, True, args.ab_window, sink=args.sink)
        parts = []
        for kind in ("plant", "controller"):
            ab = rep[kind]["observer"]["telemetry_ab"]
            on, off = ab["on"]["work_s"], ab["off"]["work_s"]
            per_run[kind].append((_pct(on["p50"], off["p50"]), _pct(on["mean"], off["mean"])))
            neighbours[kind] += [100 * r for r in neighbour_ratios(ab["windows"])]
            for side in ("on", "off"):
                w = ab[side]["work_s"]
                pooled[kind][side][0] += w["mean"] * w["count"]
                pooled[kind][side][1] += w["count"]
            parts.append(f"{kind} work p50 {us(on['p50'])} against {us(off['p50'])} "
                         f"({_pct(on['p50'], off['p50']):+.1f} %), mean {us(on['mean'])} against {us(off['mean'])} "
                         f"({_pct(on['mean'], off['mean']):+.1f} %)")
        ab = rep["plant"]["observer"]["telemetry_ab"]
        for side in ("on", "off"):
            misses[side][0] += ab[side]["deadline_misses"]
            misses[side][1] += ab[side]["deadline_misses_in_stalls"]
            misses[side][2] += ab[side]["control_periods"]
            for kind, n in ab[side]["deadline_misses_by_kind"].items():
                kinds[side][kind] = kinds[side].get(kind, 0) + n
        run_bursts = miss_bursts(rep["plant"]["deadline_miss_details"], ab["period_s"], ab["settle_s"])
        for side in ("on", "off"):
            bursts[side] += run_bursts[side]
        threads = [telemetry_threads(rep[k]) for k in ("plant", "controller")]
        cpu.append(threads)
        print(f"real time {args.realtime_s:g} s, telemetry in alternate {args.ab_window:g} s windows, run {run + 1}: "
              + "; ".join(parts))
        a, b = ab["on"], ab["off"]
        print(f"  deadline misses with telemetry {a['deadline_misses']} ({a['deadline_misses_in_stalls']} "
              f"in host stalls) of {a['control_periods']} periods, without {b['deadline_misses']} "
              f"({b['deadline_misses_in_stalls']} in host stalls) of {b['control_periods']}; "
              f"all misses of the run {rep['plant']['deadline_misses']}; bursts (misses less than "
              f"{BURST_GAP_S * 1e3:.0f} ms apart count once) {run_bursts['on']} with, {run_bursts['off']} without")
        print(f"  CPU of the whole run: plant loop {threads[0][0]:.2f} s, flusher {threads[0][1]:.2f} s, "
              f"Rerun's threads {threads[0][2]:.2f} s; controller loop {threads[1][0]:.2f} s, flusher "
              f"{threads[1][1]:.2f} s, Rerun's threads {threads[1][2]:.2f} s")
    out = {"window_s": args.ab_window, "runs": args.ab_runs, "misses_on": misses["on"][0],
           "misses_off": misses["off"][0], "misses_in_stalls_on": misses["on"][1],
           "misses_in_stalls_off": misses["off"][1], "periods_on": misses["on"][2],
           "periods_off": misses["off"][2]}
    print(f"over {args.ab_runs} runs of {args.realtime_s:g} s, telemetry on against off in the same runs:")
    for kind in ("plant", "controller"):
        p50s = sorted(r[0] for r in per_run[kind])
        means = sorted(r[1] for r in per_run[kind])
        pool = _pct(pooled[kind]["on"][0] / pooled[kind]["on"][1], pooled[kind]["off"][0] / pooled[kind]["off"][1])
        print(f"  {kind} work per step: p50 run by run {', '.join(f'{x:+.1f} %' for x in p50s)} (median "
              f"{_median(p50s):+.1f} %); mean run by run {', '.join(f'{x:+.1f} %' for x in means)} (median "
              f"{_median(means):+.1f} %); mean over all steps {pool:+.1f} %")
        out[f"{kind}_work_p50_added_percent_median"] = _median(p50s)
        out[f"{kind}_work_mean_added_percent_median"] = _median(means)
        out[f"{kind}_work_mean_added_percent_pooled"] = pool
        out[f"{kind}_work_p50_added_percent_runs"] = p50s
        nb = np.asarray(neighbours[kind])
        if nb.size:
            q1, med, q3 = np.percentile(nb, [25, 50, 75])
            print(f"  {kind} mean work of each off window against the on windows around it ({nb.size} windows): "
                  f"median {med:+.1f} %, quartiles {q1:+.1f} % and {q3:+.1f} %, {int((nb > 0).sum())} of "
                  f"{nb.size} windows higher with telemetry")
            out[f"{kind}_window_added_percent_median"] = float(med)
            out[f"{kind}_window_added_percent_quartiles"] = [float(q1), float(q3)]
    on, off = misses["on"], misses["off"]
    print(f"  deadline misses with telemetry {on[0]} of {on[2]} periods ({100 * on[0] / max(1, on[2]):.3f} %, "
          f"{on[1]} in host stalls), without {off[0]} of {off[2]} ({100 * off[0] / max(1, off[2]):.3f} %, "
          f"{off[1]} in host stalls)")
    print(f"  deadline misses by kind (see hil.nodes.plant), with telemetry {kinds['on']}, without {kinds['off']}")
    print(f"  bursts of misses (less than {BURST_GAP_S * 1e3:.0f} ms apart count once): with telemetry "
          f"{bursts['on']}, without {bursts['off']}")
    out.update(miss_kinds_on=kinds["on"], miss_kinds_off=kinds["off"], miss_bursts_on=bursts["on"],
               miss_bursts_off=bursts["off"])
    flusher = _median([t[0][1] + t[1][1] for t in cpu])
    rerun = _median([t[0][2] + t[1][2] for t in cpu])
    loops = _median([t[0][0] + t[1][0] for t in cpu])
    print(f"  CPU per run, both nodes (median): loops {loops:.2f} s, telemetry flushers {flusher:.2f} s, other "
          f"threads (Rerun's, the parent watch) {rerun:.2f} s")
    out.update(cpu_loops_s=loops, cpu_flushers_s=flusher, cpu_other_threads_s=rerun)
    return out


def whole_run_pairs(args) -> dict:
    """Pairs of real-time runs, one with telemetry and one without (the host's drift between the
    two runs of a pair is part of what this measures; see ab_runs for the steadier figure)."""
    runs = {False: [], True: []}
    for pair in range(args.pairs):
        # Alternate the order (off-on, on-off, ...), so that a drift of the host's noise over the
        # run does not favour one setting.
        for tel in ((False, True) if pair % 2 == 0 else (True, False)):
            rep = demo(args.realtime_s, False, args.fifo, tel, sink=args.sink)
            p, c = rep["plant"], rep["controller"]
            r = {"misses": p["deadline_misses"], "in_stalls": p["deadline_misses_in_stalls"],
                 "plant_work_p50": p["work_s"]["p50"], "controller_work_p50": c["work_s"]["p50"],
                 "plant_work": p["work_s"]["mean"], "controller_work": c["work_s"]["mean"]}
            runs[tel].append(r)
            print(f"real time {args.realtime_s:g} s, pair {pair + 1}, telemetry {'on ' if tel else 'off'}: "
                  f"deadline misses {r['misses']} ({r['in_stalls']} in host stalls); work per step: plant "
                  f"p50 {us(r['plant_work_p50'])} mean {us(r['plant_work'])}, controller p50 "
                  f"{us(r['controller_work_p50'])} mean {us(r['controller_work'])}")
    out = {}
    for key in ("plant_work_p50", "controller_work_p50"):
        r = sorted(_pct(on[key], off[key]) for off, on in zip(runs[False], runs[True], strict=True))
        print(f"  {key.replace('_', ' ')}, telemetry on against off, pair by pair: "
              f"{', '.join(f'{x:+.1f} %' for x in r)}; median {_median(r):+.1f} %")
        out[f"{key}_added_percent_median"] = _median(r)
    out["misses_off"] = sum(r["misses"] for r in runs[False])
    out["misses_on"] = sum(r["misses"] for r in runs[True])
    print(f"  over {args.pairs} pairs: deadline misses off {out['misses_off']} against on {out['misses_on']}")
    return out


def telemetry_overhead(args) -> None:
    """Added loop time and deadline misses with telemetry on (saved to a file) against off."""
    result = {}
    noise = host_noise()
    print_noise("before", noise)
    result["host_noise_before"] = noise
    if args.lockstep_runs:
        loops = {False: [], True: []}
        for _ in range(args.lockstep_runs):  # interleaved, so drifts of the machine's load hit both alike
            for tel in (False, True):
                p = demo(args.lockstep_s, True, False, tel, sink=args.sink)["plant"]
                loops[tel].append(p["loop_wall_s"] / p["control_periods"])
        off, on = _median(loops[False]), _median(loops[True])
        print(f"lockstep {args.lockstep_s:g} s, per control step (median of {args.lockstep_runs}): telemetry off "
              f"{off * 1e6:.1f} us, on {on * 1e6:.1f} us -> {_pct(on, off):+.1f} %")
        result["lockstep"] = {"step_off_us": off * 1e6, "step_on_us": on * 1e6, "added_percent": _pct(on, off)}
    if args.ab_runs:
        result["realtime_ab"] = ab_runs(args)
    if args.pairs:
        result["realtime_pairs"] = whole_run_pairs(args)
    noise = host_noise()
    print_noise("after", noise)
    result["host_noise_after"] = noise
    print(json.dumps(result))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realtime-s", type=float, default=60.0)
    ap.add_argument("--lockstep-s", type=float, default=30.0)
    ap.add_argument("--lockstep-runs", type=int, default=3, help="lockstep pairs, interleaved")
    ap.add_argument("--fifo", action="store_true", help="SCHED_FIFO in both nodes")
    ap.add_argument("--ab-runs", type=int, default=3,
                    help="real-time runs with telemetry on and off in alternate windows")
    ap.add_argument("--ab-window", type=float, default=3.0, help="the windows, seconds")
    ap.add_argument("--sink", choices=("save", "serve"), default="save",
                    help="save to a file, or serve (gRPC and web viewer on 127.0.0.1, no browser)")
    ap.add_argument("--pairs", type=int, default=0, help="also this many pairs of whole runs, one on and one off")
    telemetry_overhead(ap.parse_args())


if __name__ == "__main__":
    main()
