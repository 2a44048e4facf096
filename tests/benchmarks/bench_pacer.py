"""Benchmark of hil.timing.Pacer at 400 Hz: lateness, missed periods and CPU use per pacing mode.

Modes, run one after the other in this process, then printed side by side:
  sleep       plain sleep to the deadline (spin_s=0), for reference
  spin        sleep, then spin on perf_counter for the last 300 µs (the default)
  spin+fifo   the same under SCHED_FIFO (skipped if not permitted)

Usage: python tests/benchmarks/bench_pacer.py [SECONDS_PER_MODE=10] [--rate HZ] [--json]
Not a test: the figures depend on the machine and on VM stalls.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from hil.timing import Pacer, reset_normal_priority, try_realtime_priority  # noqa: E402


def run_mode(name: str, seconds: float, rate: float, spin_s: float, fifo: bool) -> dict:
    if fifo and not try_realtime_priority(10):
        return {"mode": name, "skipped": "SCHED_FIFO not permitted"}
    try:
        period = 1.0 / rate
        n = int(round(seconds * rate))
        pacer = Pacer(period, spin_s=spin_s)
        wall0, cpu0 = time.perf_counter(), time.process_time()
        while pacer.tick < n:
            pacer.wait()
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    finally:
        if fifo:
            reset_normal_priority()
    s = pacer.stats.summary()
    return {
        "mode": name,
        "ticks": pacer.tick,
        "wakeups": s["count"],
        "missed": pacer.missed,
        "p50_us": s["p50"] * 1e6,
        "p99_us": s["p99"] * 1e6,
        "max_us": s["max"] * 1e6,
        "mean_us": s["mean"] * 1e6,
        "cpu_percent": 100.0 * cpu / wall,
        "wall_s": wall,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seconds", nargs="?", type=float, default=10.0, help="seconds per mode")
    ap.add_argument("--rate", type=float, default=400.0, help="pacing rate in Hz (default 400)")
    ap.add_argument("--spin", type=float, default=3e-4, help="spin window in s (default 3e-4)")
    ap.add_argument("--json", action="store_true", help="print only one JSON line")
    args = ap.parse_args(argv)

    modes = [("sleep", 0.0, False), ("spin", args.spin, False), ("spin+fifo", args.spin, True)]
    results = []
    for name, spin, fifo in modes:
        if not args.json:
            print(f"running {name} for {args.seconds:g} s at {args.rate:g} Hz ...", flush=True)
        results.append(run_mode(name, args.seconds, args.rate, spin, fifo))

    if not args.json:
        done = [r for r in results if "skipped" not in r]
        rows = [("lateness p50 [µs]", "p50_us", "{:.2f}"), ("lateness p99 [µs]", "p99_us", "{:.2f}"),
                ("lateness max [µs]", "max_us", "{:.1f}"), ("lateness mean [µs]", "mean_us", "{:.2f}"),
                ("missed periods", "missed", "{:d}"), ("wake-ups", "wakeups", "{:d}"),
                ("CPU [% of a core]", "cpu_percent", "{:.1f}")]
        print()
        print(f"{'':22}" + "".join(f"{r['mode']:>14}" for r in done))
        for label, key, fmt in rows:
            print(f"{label:22}" + "".join(f"{fmt.format(r[key]):>14}" for r in done))
        for r in results:
            if "skipped" in r:
                print(f"{r['mode']}: skipped ({r['skipped']})")
        by = {r["mode"]: r for r in done}
        if "sleep" in by and "spin" in by:
            print(f"p99 ratio sleep/spin: {by['sleep']['p99_us'] / by['spin']['p99_us']:.3g}x")
        if "spin" in by and "spin+fifo" in by:
            print(f"p99 ratio spin/spin+fifo: "
                  f"{by['spin']['p99_us'] / by['spin+fifo']['p99_us']:.3g}x")
    print(json.dumps({"bench": "pacer", "rate_hz": args.rate, "seconds_per_mode": args.seconds,
                      "results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
