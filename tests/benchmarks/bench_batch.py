"""Speed of the batch simulator against the scalar path, side by side in one run.

    python tests/benchmarks/bench_batch.py [--sizes 1,100,1000,10000] [--engines numba,numpy] [--repeat 3]

Prints, for the paper's 130 s run:
  - the whole `hil simulate` command (start-up included) against the plain pure-Python script
    tests/benchmarks/plain_loop.py, each run --repeat times as a fresh process: wall p50 and max;
  - the in-process scalar run (hil.simulate.run_in_process);
  - the batch at each N and engine, each in a fresh process: the whole simulate_batch call
    (packing the runs included, numba's compilation excluded: it is cached on disk after the
    first run, and a warm-up run of N = 1 comes first) per run, and the process's peak RSS.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

CHILD = r"""
import json, resource, sys, time
from hil.scenario import load_scenario
from hil.batch import simulate_batch
engine, n = sys.argv[1], int(sys.argv[2])
s = load_scenario("paper-constant")
simulate_batch([(s, "fuzzy")], duration_s=1.0, engine=engine)  # warm: numba loads its cache
t = time.perf_counter()
res = simulate_batch([(s, "fuzzy")] * n, engine=engine)
wall = time.perf_counter() - t
rms = res.metrics[0]["rms_2nd_m"]
print(json.dumps({"wall_s": wall, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "rms_2nd_mm": rms * 1e3, "diverged": res.diverged}))
"""


def timed(cmd: list[str]) -> tuple[float, str]:
    t = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, env=dict(os.environ, CI="1")).stdout
    return time.perf_counter() - t, out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="1,100,1000,10000")
    ap.add_argument("--engines", default="numba,numpy")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--numpy-max", type=int, default=1000, help="largest N run with the numpy kernel")
    args = ap.parse_args()
    py = sys.executable

    cmd_hil = [py, "-m", "hil", "simulate"]
    cmd_plain = [py, str(HERE / "plain_loop.py")]
    walls = {"hil simulate": [], "plain script": []}
    for _ in range(args.repeat):  # alternate, so that both see the same machine
        for name, cmd in (("hil simulate", cmd_hil), ("plain script", cmd_plain)):
            w, out = timed(cmd)
            walls[name].append(w)
    print("whole command, 130 s paper run (fresh process each):")
    for name, w in walls.items():
        print(f"  {name:13s} p50 {statistics.median(w):.3f} s  max {max(w):.3f} s  "
              f"({130 / statistics.median(w):.0f}x real time)")
    ratio = statistics.median(walls["plain script"]) / statistics.median(walls["hil simulate"])
    print(f"  hil simulate against the plain script: {ratio:.2f}x as fast")

    from hil.scenario import load_scenario
    from hil.simulate import run_in_process

    s = load_scenario("paper-constant")
    w = []
    for _ in range(args.repeat):
        t = time.perf_counter()
        run_in_process(s)
        w.append(time.perf_counter() - t)
    print(f"in-process scalar run: p50 {statistics.median(w) * 1e3:.0f} ms per run")

    print("batch, per 130 s run (fresh process per row):")
    print(f"  {'engine':6s} {'N':>6s} {'per run':>10s} {'whole call':>11s} {'peak RSS':>9s}")
    for engine in args.engines.split(","):
        for n in (int(x) for x in args.sizes.split(",")):
            if engine == "numpy" and n > args.numpy_max:
                continue
            _, out = timed([py, "-c", CHILD, engine, str(n)])
            r = json.loads(out.strip().splitlines()[-1])
            print(f"  {engine:6s} {n:6d} {r['wall_s'] / n * 1e3:8.2f} ms {r['wall_s']:9.2f} s "
                  f"{r['peak_rss_mb']:6.0f} MB  (RMS {r['rms_2nd_mm']:.3f} mm, {r['diverged']} diverged)")


if __name__ == "__main__":
    main()
