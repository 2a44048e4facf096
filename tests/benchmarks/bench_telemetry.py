"""Benchmark of the telemetry hot path: a 400 Hz control step with telemetry off vs save=<tmp>.rrd.

Two measurements, each with both settings side by side (runs interleaved: off, save, off, save):

  unpaced  N control steps back to back; per-step time = the step's float math (~30 µs, like
           the firmware's fuzzy update) plus its telemetry appends (one group of the 10
           controller signals, one of 3 timing signals). The Rerun flusher thread competes for
           the GIL and the CPU, so this is the worst case for added cost.
  paced    the same step under hil.timing.Pacer at 400 Hz; reports the step time and the
           wake-up lateness, which is where a flusher holding the GIL would show.

Prints p50/p99/max of the per-step time and the ratio of the means (target: < 5 % added).

Usage: python tests/benchmarks/bench_telemetry.py [--steps N] [--paced-seconds S] [--json]
Not a test: the figures depend on the machine and on VM stalls.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("CI", "1")  # no Rerun analytics
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402

from hil.telemetry import CONTROLLER, CONTROLLER_SIGNALS, open_telemetry, read_recording  # noqa: E402
from hil.timing import Pacer  # noqa: E402

PERIOD_NS = 2_500_000
TIMING_SIGNALS = ("timing/jitter", "timing/overruns", "bus/frames_per_s")
MAIN_SIGNALS = tuple(s for s in CONTROLLER_SIGNALS if s not in TIMING_SIGNALS)


def make_step(target_us: float = 30.0):
    """A pure-Python float workload calibrated to about ``target_us`` per call."""
    centres = [(-1.0 + 0.25 * i) for i in range(9)]

    def work(n: int, x: float) -> float:
        acc = 0.0
        for _ in range(n):
            for c in centres:
                d = x - c
                acc += math.exp(-d * d * 8.0) * d
            x = 0.999 * x + 1e-4
        return acc

    n = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(200):
            work(n, 0.3)
        per = (time.perf_counter() - t0) / 200 * 1e6
        if per >= target_us or n > 10_000:
            break
        n = max(n + 1, int(n * target_us / max(per, 1e-3)))
    return lambda k: work(n, 0.3 + 1e-6 * k), n


def run(mode: str, sink: str, steps: int, step, tmp: Path, paced: bool) -> dict:
    specs = ["off"] if sink == "off" else [f"save={tmp / f'{mode}-{time.monotonic_ns()}.rrd'}"]
    tel = open_telemetry(CONTROLLER, specs, notify=lambda m: None)
    main = tel.group(CONTROLLER, MAIN_SIGNALS)
    timing = tel.group(CONTROLLER, TIMING_SIGNALS)
    times = np.empty(steps, dtype=np.int64)
    appends = np.empty(steps, dtype=np.int64)
    pacer = Pacer(PERIOD_NS / 1e9) if paced else None
    clock = time.perf_counter_ns
    wall0, thread0, proc0 = time.perf_counter(), time.thread_time(), time.process_time()
    k_main = len(MAIN_SIGNALS)
    for k in range(steps):
        if pacer is not None:
            pacer.wait()
        t0 = clock()
        y = step(k)
        t1 = clock()
        t_ns = k * PERIOD_NS
        main.append(t_ns, (y,) * k_main)
        timing.append(t_ns, (1e-6, 0.0, 800.0))
        t2 = clock()
        times[k] = t2 - t0
        appends[k] = t2 - t1
    wall, thread_cpu, proc_cpu = (time.perf_counter() - wall0, time.thread_time() - thread0,
                                  time.process_time() - proc0)
    tel.close()
    out = {
        "mode": mode, "sink": sink, "steps": steps,
        "mean_us": float(times.mean()) / 1e3,
        "p50_us": float(np.percentile(times, 50)) / 1e3,
        "p99_us": float(np.percentile(times, 99)) / 1e3,
        "max_us": float(times.max()) / 1e3,
        "append_mean_us": float(appends.mean()) / 1e3,
        "append_p99_us": float(np.percentile(appends, 99)) / 1e3,
        "loop_cpu_us": thread_cpu / steps * 1e6,  # CPU of the loop thread per step
        "other_cpu_pct": 100 * (proc_cpu - thread_cpu) / wall,  # flusher + Rerun's threads
    }
    if pacer is not None:
        s = pacer.stats.summary()
        out.update(late_p50_us=s["p50"] * 1e6, late_p99_us=s["p99"] * 1e6, late_max_us=s["max"] * 1e6,
                   missed=pacer.missed)
    st = tel.stats()
    out["dropped"] = st.get("rows_dropped", 0) + sum(v["dropped_rows"] for v in st.get("sinks", {}).values())
    if sink != "off":
        path = Path(specs[0].split("=", 1)[1])
        rec = read_recording(path)
        out["rows_in_file"] = int(len(rec[f"/{CONTROLLER}/{MAIN_SIGNALS[0]}"][0]))
        out["file_mib"] = path.stat().st_size / 2**20
    return out


def merge(results: list[dict]) -> dict:
    """Median over the interleaved runs (max for the maxima): robust to a busy neighbour."""
    keys = ("mean_us", "p50_us", "p99_us", "max_us", "append_mean_us", "append_p99_us", "late_p50_us",
            "late_p99_us", "late_max_us", "loop_cpu_us", "other_cpu_pct")
    out = dict(results[0])
    for key in keys:
        if key in out:
            vals = [r[key] for r in results]
            out[key] = max(vals) if key.endswith("max_us") else float(np.median(vals))
    for key in ("steps", "dropped", "missed", "rows_in_file"):
        if key in out:
            out[key] = sum(r[key] for r in results)
    return out


def loop_cpu(r: dict) -> str:
    # in paced runs the loop thread's CPU is mostly the pacer's spin: not comparable
    return f"{r['loop_cpu_us']:.2f}" if r["mode"] == "unpaced" else "-"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20_000, help="unpaced steps per run (default 20000)")
    ap.add_argument("--paced-seconds", type=float, default=3.0, help="seconds per paced run (default 3; 0 skips)")
    ap.add_argument("--repeat", type=int, default=5, help="interleaved runs per setting (default 5)")
    ap.add_argument("--json", action="store_true", help="print one JSON line")
    args = ap.parse_args(argv)

    step, n = make_step()
    t0 = time.perf_counter()
    for k in range(2000):
        step(k)
    step_us = (time.perf_counter() - t0) / 2000 * 1e6
    report: dict = {"step_work_us": step_us, "work_iterations": n, "results": [],
                    "loadavg_before": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory(prefix="bench-telemetry-") as d:
        tmp = Path(d)
        plans = [("unpaced", args.steps, False)]
        if args.paced_seconds > 0:
            plans.append(("paced", int(args.paced_seconds * 1e9 / PERIOD_NS), True))
        for mode, steps, paced in plans:
            runs: dict[str, list[dict]] = {"off": [], "save": []}
            for _ in range(args.repeat):
                for sink in ("off", "save"):
                    runs[sink].append(run(mode, sink, steps, step, tmp, paced))
            off, save = merge(runs["off"]), merge(runs["save"])
            report["results"] += [off, save]
            report[f"{mode}_mean_ratio"] = save["mean_us"] / off["mean_us"]
            report[f"{mode}_cpu_ratio"] = save["loop_cpu_us"] / off["loop_cpu_us"]
    report["loadavg_after"] = os.getloadavg()[0]

    if args.json:
        print(json.dumps(report))
        return 0
    print(f"control step work: {step_us:.1f} µs ({n} iterations); "
          f"appends per step: {len(MAIN_SIGNALS)} + {len(TIMING_SIGNALS)} values in 2 groups")
    head = f"{'mode':8} {'sink':5} {'steps':>7} {'mean':>8} {'p50':>8} {'p99':>8} {'max':>9} " \
           f"{'app.mean':>8} {'app.p99':>8} {'loopCPU':>8} {'other%':>6}   " \
           f"{'late p50':>8} {'late p99':>8} {'late max':>9} {'missed':>6} {'dropped':>7} {'rows in file':>12}"
    print(head)
    print("-" * len(head))
    for r in report["results"]:
        late = (f"{r['late_p50_us']:8.1f} {r['late_p99_us']:8.1f} {r['late_max_us']:9.1f} {r['missed']:6d}"
                if "late_p50_us" in r else f"{'':8} {'':8} {'':9} {'':6}")
        print(f"{r['mode']:8} {r['sink']:5} {r['steps']:7d} {r['mean_us']:8.2f} {r['p50_us']:8.2f} "
              f"{r['p99_us']:8.2f} {r['max_us']:9.1f} {r['append_mean_us']:8.2f} {r['append_p99_us']:8.2f} "
              f"{loop_cpu(r):>8} {r['other_cpu_pct']:6.1f}   {late} {r['dropped']:7d} {r.get('rows_in_file', ''):>12}")
    print("(µs; medians over the interleaved runs, max = largest; step = control math + telemetry appends;")
    print(" app.* = the appends alone; loopCPU = CPU time of the loop thread per step; other% = CPU of the")
    print(" flusher and Rerun's threads, % of one core; late = pacer wake-up lateness)")
    print(f"load average before/after: {report['loadavg_before']:.2f} / {report['loadavg_after']:.2f} "
          f"on {os.cpu_count()} CPUs")
    for mode in ("unpaced", "paced"):
        if f"{mode}_mean_ratio" in report:
            ratio = report[f"{mode}_mean_ratio"]
            cpu = report[f"{mode}_cpu_ratio"]
            extra = f"; loop-thread CPU {100 * (cpu - 1):+.1f} %" if mode == "unpaced" else ""
            print(f"{mode}: mean step time with telemetry / without = {ratio:.3f} "
                  f"({100 * (ratio - 1):+.1f} %, target < +5 %){extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
