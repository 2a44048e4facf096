"""HIL loop over the bus: real-time deadline misses and latency, lockstep speed beside the raw RTT.

    python tests/benchmarks/bench_hil.py [--realtime-s 60] [--lockstep-s 60] [--fifo]
    python tests/benchmarks/bench_hil.py --telemetry [--realtime-s 60] [--ab-runs 3] [--ab-window 3]
                                         [--lockstep-s 30] [--lockstep-runs 3] [--pairs 0]

Runs, in one go and on the same default bus (udp_multicast, interface-local group, fresh ports):
  1. a real-time `hil demo` of --realtime-s seconds: deadline misses (all, and those inside host
     stalls), sensor-to-command latency p50/p99/max, period jitter of both nodes;
  2. a lockstep `hil demo` of --lockstep-s seconds: simulated seconds per wall second of the loop;
  3. the raw ping-pong round trip of the same bus (tests/benchmarks/bench_bus_roundtrip.py, busy
     polling as lockstep does, and blocking as real time does), so the lockstep figure can be read
     against what the bus itself allows.
With --telemetry, instead: what telemetry (saved to a file, as `hil demo --rerun save=`) costs:
  1. lockstep runs with and without it, interleaved: the loop time per control step;
  2. real-time runs with telemetry on and off in alternate windows of the same run (`--rerun-ab`):
     loop work per step and deadline misses of both kinds of window, so the host's drift from
     minute to minute (tens of percent here) cancels out; and the CPU of the telemetry threads;
  3. optionally (--pairs), pairs of whole real-time runs, one with telemetry and one without.
Not a test: figures depend on the machine and its stalls. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
os.environ.setdefault("CI", "1")

from hil.bus.config import parse_bus_spec  # noqa: E402
from hil.demo import DemoOptions, run_demo  # noqa: E402
from hil.scenario import load_scenario  # noqa: E402
from hil.telemetry import TelemetrySession  # noqa: E402
from hil.telemetry.ab import ABWindows, neighbour_ratios  # noqa: E402

HERE = Path(__file__).resolve().parent


SINK = "save"  # --sink: where telemetry goes when it is on


def demo(duration: float, lockstep: bool, fifo: bool, telemetry: bool = False, ab_s: float | None = None) -> dict:
    """One `hil demo`; with ``telemetry``, to the --sink: ``save`` as `hil demo --rerun save=` does
    (each node writes a part, merged after the run), ``serve`` to a gRPC server and web viewer on
    127.0.0.1 that no browser watches; ``ab_s``: telemetry in alternate windows (--rerun-ab)."""
    scenario = load_scenario("paper-constant")
    with tempfile.TemporaryDirectory() as d:
        sinks = ([f"save={d}/run.rrd"] if SINK == "save" else [SINK]) if telemetry else ["off"]
        with TelemetrySession.for_parent(sinks, ab_period_s=ab_s, notify=lambda m: None) as session:
            opts = DemoOptions(scenario=scenario, scenario_ref="paper-constant", duration_s=duration,
                               bus=parse_bus_spec(None), lockstep=lockstep, realtime_priority=fifo,
                               telemetry_args=session.child_args(), run_dir=Path(d))
            res = run_demo(opts)
    if not res.ok:
        raise SystemExit(f"demo failed: {res.failures}")
    return res.reports


ECHO = """
import sys, can
from hil.bus.config import parse_bus_spec, open_bus
bus = open_bus(parse_bus_spec(None, ["port=" + sys.argv[1]]))
print("ready", flush=True)
poll = sys.argv[2] == "poll"
while True:
    m = bus.recv(0.0 if poll else 1.0)
    if m is None or m.arbitration_id != 0x7A0:
        continue
    if m.data[0] == 0xFF:
        break
    bus.send(can.Message(arbitration_id=0x7A1, data=m.data, is_extended_id=False))
bus.shutdown()
"""


def rtt(n: int, poll: bool) -> dict:
    """Unpaced ping-pong between two processes, back to back like lockstep (python-can only)."""
    import time

    import can

    from hil.bus.config import fresh_port, open_bus
    from hil.timing import TimingStats

    port = fresh_port()
    child = subprocess.Popen([sys.executable, "-c", ECHO, str(port), "poll" if poll else "block"],
                             stdout=subprocess.PIPE, text=True)
    child.stdout.readline()
    bus = open_bus(parse_bus_spec(None, [f"port={port}"]))
    stats = TimingStats()
    try:
        for i in range(n + 50):
            t0 = time.perf_counter()
            bus.send(can.Message(arbitration_id=0x7A0, data=bytes([i & 0x7F] * 8), is_extended_id=False))
            while True:
                m = bus.recv(0.0 if poll else 0.05)
                if m is None and not poll:
                    break
                if m is not None and m.arbitration_id == 0x7A1:
                    break
                if time.perf_counter() - t0 > 0.05:
                    break
            if i >= 50:
                stats.add(time.perf_counter() - t0)
        bus.send(can.Message(arbitration_id=0x7A0, data=bytes([0xFF] * 8), is_extended_id=False))
    finally:
        bus.shutdown()
        child.wait(5)
    s = stats.summary()
    return {"p50_us": s["p50"] * 1e6, "p99_us": s["p99"] * 1e6, "max_us": s["max"] * 1e6}


NOISE = """
import sys, time
end = time.perf_counter() + float(sys.argv[1]); last = time.perf_counter(); gaps = [0, 0, 0]
while last < end:
    now = time.perf_counter()
    g = now - last
    if g > 0.5e-3:
        gaps[0] += 1
        gaps[1] += g > 1e-3
        gaps[2] += g > 5e-3
    last = now
print(*gaps)
"""


def host_noise(seconds: float = 3.0) -> dict:
    """How often this VM takes the CPU away: a spin loop's gaps > 0.5, 1 and 5 ms, per second.

    Measured with one core spinning, then both (the nodes use both). On this machine both cores
    spinning is sometimes throttled hard (tens of gaps > 1 ms a second) while one core is not: the
    real-time and lockstep figures of the same run should be read against these.
    """
    def run(cores: list[int]) -> list[float]:
        procs = []
        for c in cores:
            cmd = [sys.executable, "-c", NOISE, str(seconds)]
            if hasattr(os, "sched_setaffinity"):
                cmd = ["taskset", "-c", str(c), *cmd] if shutil.which("taskset") else cmd
            procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True))
        counts = [list(map(int, p.communicate()[0].split())) for p in procs]
        return [sum(c[i] for c in counts) / len(counts) / seconds for i in range(3)]

    one, both = run([0]), run([0, 1])
    return {"one_core_gaps_per_s": {">0.5ms": one[0], ">1ms": one[1], ">5ms": one[2]},
            "two_cores_gaps_per_s": {">0.5ms": both[0], ">1ms": both[1], ">5ms": both[2]}}


def print_noise(label: str, n: dict) -> None:
    a, b = n["one_core_gaps_per_s"], n["two_cores_gaps_per_s"]
    print(f"host noise {label}: spin-loop gaps per second, one core: >0.5 ms {a['>0.5ms']:.1f}, >1 ms {a['>1ms']:.1f}, "
          f">5 ms {a['>5ms']:.1f}; both cores: >0.5 ms {b['>0.5ms']:.1f}, >1 ms {b['>1ms']:.1f}, >5 ms {b['>5ms']:.1f}")


def miss_clustering(plant: dict) -> str:
    """How the misses spread over the run: a few bad seconds (host hiccups) or everywhere."""
    times = plant.get("deadline_miss_times_s") or []
    seconds = max(1, int(round(plant["sim_time_s"])))
    if not times:
        return "misses by second: none"
    per = np.bincount(np.minimum(np.asarray(times, dtype=int), seconds - 1), minlength=seconds)
    worst = np.sort(per)[::-1]
    top = int(worst[: max(1, seconds // 20)].sum())
    return (f"misses by second: {int((per > 0).sum())} of {seconds} seconds have any, the worst second "
            f"{int(worst[0])}, the worst 5 % of seconds {top} of {len(times)}")


def us(v) -> str:
    return "n/a" if v is None else f"{v * 1e6:.0f} us"


def realtime_run(args, run: int) -> dict:
    """One real-time demo of --realtime-s seconds; prints its figures, returns the main ones."""
    rep = demo(args.realtime_s, False, args.fifo)
    p, c = rep["plant"], rep["controller"]
    periods = p["control_periods"]
    lat = p["latency_s"]
    print(f"real time, {args.realtime_s:g} s at 400 Hz{' (SCHED_FIFO)' if args.fifo else ''}, run {run + 1}:")
    print(f"  deadline misses {p['deadline_misses']} of {periods} ({100 * p['deadline_misses'] / periods:.3f} %), "
          f"of which {p['deadline_misses_in_stalls']} inside host stalls "
          f"(outside stalls: {100 * (p['deadline_misses'] - p['deadline_misses_in_stalls']) / periods:.3f} %); "
          f"commands on time by their frame timestamp but taken in late by a held-up plant: {p['late_pickups']}")
    print(f"  sensor-to-command latency p50 {us(lat['p50'])}  p99 {us(lat['p99'])}  max {us(lat['max'])}")
    print("  " + miss_clustering(p))
    print(f"  plant period lateness p50 {us(p['jitter_s']['p50'])} p99 {us(p['jitter_s']['p99'])}; "
          f"controller p50 {us(c['jitter_s']['p50'])} p99 {us(c['jitter_s']['p99'])}; "
          f"controller late samples {c['late_samples']}, overruns {c['loop_overruns']}")
    print(f"  rehearsals that made a wake-up late (> 20 us): plant {p['rehearsal_overruns']} of {p['rehearsals']}, "
          f"controller {c['rehearsal_overruns']} of {c['rehearsals']}")
    print(f"  work per step: plant p50 {us(p['work_s']['p50'])} p99 {us(p['work_s']['p99'])}; "
          f"controller p50 {us(c['work_s']['p50'])} p99 {us(c['work_s']['p99'])}")
    return {"deadline_miss_percent": 100 * p["deadline_misses"] / periods,
            "deadline_misses": p["deadline_misses"], "in_stalls": p["deadline_misses_in_stalls"],
            "late_pickups": p["late_pickups"],
            "latency_p50_s": lat["p50"], "latency_p99_s": lat["p99"], "latency_max_s": lat["max"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realtime-s", type=float, default=60.0)
    ap.add_argument("--lockstep-s", type=float, default=60.0)
    ap.add_argument("--rtt-n", type=int, default=4000)
    ap.add_argument("--realtime-runs", type=int, default=1, help="real-time runs, one after the other")
    ap.add_argument("--lockstep-runs", type=int, default=3, help="lockstep runs, one after the other")
    ap.add_argument("--fifo", action="store_true", help="SCHED_FIFO in both nodes (real-time run)")
    ap.add_argument("--telemetry", action="store_true",
                    help="instead: telemetry off against save=file, side by side "
                         "(lockstep loop time, real-time misses)")
    ap.add_argument("--ab-runs", type=int, default=3,
                    help="with --telemetry: real-time runs with telemetry on and off in alternate windows")
    ap.add_argument("--ab-window", type=float, default=3.0, help="with --telemetry: the windows, seconds")
    ap.add_argument("--sink", choices=("save", "serve"), default="save",
                    help="with --telemetry: save to a file, or serve (gRPC and web viewer on 127.0.0.1, no browser)")
    ap.add_argument("--pairs", type=int, default=0,
                    help="with --telemetry: also this many pairs of whole runs, one on and one off")
    args = ap.parse_args()
    result = {}
    if args.telemetry:
        global SINK
        SINK = args.sink
        telemetry_overhead(args)
        return

    noise = host_noise()
    print_noise("before", noise)
    result["host_noise_before"] = noise
    result["realtime"] = []
    for run in range(args.realtime_runs):
        result["realtime"].append(realtime_run(args, run))
    if args.realtime_runs > 1:
        pct = sorted(r["deadline_miss_percent"] for r in result["realtime"])
        p99 = sorted(r["latency_p99_s"] for r in result["realtime"])
        print(f"real time, {args.realtime_runs} runs: deadline misses median {pct[len(pct) // 2]:.3f} % "
              f"({pct[0]:.3f} to {pct[-1]:.3f} %), latency p99 median {us(p99[len(p99) // 2])}")

    runs = []
    for i in range(args.lockstep_runs):
        p = demo(args.lockstep_s, True, False)["plant"]
        factor = p["sim_time_s"] / p["loop_wall_s"]
        per_step = p["loop_wall_s"] / p["control_periods"]
        step = p["lockstep_step_s"]
        runs.append((factor, per_step))
        print(f"lockstep run {i + 1}, {args.lockstep_s:g} s: loop {p['loop_wall_s']:.2f} s wall -> {factor:.1f}x real "
              f"time, {per_step * 1e6:.0f} us per control step (p50 {us(step['p50'])}, p99 {us(step['p99'])}, "
              f"max {us(step['max'])})")
    factor, per_step = sorted(runs)[len(runs) // 2]
    print(f"lockstep median of {len(runs)} runs: {factor:.1f}x real time ({min(r[0] for r in runs):.1f} to "
          f"{max(r[0] for r in runs):.1f}x)")
    raw_poll = rtt(args.rtt_n, True)
    raw_block = rtt(args.rtt_n, False)
    print(f"raw round trip of the same bus: busy-polling p50 {raw_poll['p50_us']:.0f} us "
          f"p99 {raw_poll['p99_us']:.0f} us; "
          f"blocking p50 {raw_block['p50_us']:.0f} us p99 {raw_block['p99_us']:.0f} us")
    print(f"  lockstep step / raw busy-poll RTT p50 = {per_step * 1e6 / raw_poll['p50_us']:.2f}")
    result["lockstep"] = {"realtime_factor": factor, "us_per_step": per_step * 1e6,
                          "realtime_factors": [r[0] for r in runs],
                          "raw_rtt_poll_p50_us": raw_poll["p50_us"], "raw_rtt_block_p50_us": raw_block["p50_us"]}
    noise = host_noise()
    print_noise("after", noise)
    result["host_noise_after"] = noise
    print(json.dumps(result))


def _pct(on: float, off: float) -> float:
    return 100 * (on / off - 1)


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else float("nan")


def telemetry_threads(rep: dict) -> tuple[float, float, float]:
    """CPU seconds of a node's loop thread, its telemetry flusher, and all other threads (Rerun's)."""
    th = rep.get("threads_cpu_s") or {}
    loop = th.get("loop", 0.0)
    flusher = sum(v for k, v in th.items() if k.startswith("hil-telemetry"))
    return loop, flusher, sum(th.values()) - loop - flusher


# A host stall or slow phase of tens of ms makes a run of misses, one every period: counted one by
# one, a single such event outweighs everything else.
BURST_GAP_S = 0.05


def miss_bursts(details: list[dict], period_s: float, settle_s: float) -> dict[str, int]:
    """Bursts of deadline misses in the counted parts of on and off windows (``--rerun-ab``)."""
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
    """Real-time runs with telemetry on and off in alternate windows of one run (--rerun-ab)."""
    per_run = {"plant": [], "controller": []}
    pooled = {k: {"on": [0.0, 0], "off": [0.0, 0]} for k in per_run}  # sum of work, steps
    misses = {"on": [0, 0, 0], "off": [0, 0, 0]}  # misses, of which in stalls, control periods
    kinds = {"on": {}, "off": {}}  # misses by kind (see hil.nodes.plant)
    bursts = {"on": 0, "off": 0}  # misses closer than BURST_GAP_S to the one before count once
    cpu = []
    neighbours = {"plant": [], "controller": []}  # each off window against the on windows around it
    for run in range(args.ab_runs):
        rep = demo(args.realtime_s, False, args.fifo, True, args.ab_window)
        parts = []
        for kind in ("plant", "controller"):
            ab = rep[kind]["telemetry_ab"]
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
        ab = rep["plant"]["telemetry_ab"]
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
            rep = demo(args.realtime_s, False, args.fifo, tel)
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
                p = demo(args.lockstep_s, True, False, tel)["plant"]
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


if __name__ == "__main__":
    main()
