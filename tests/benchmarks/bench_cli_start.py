"""Start-up of the command line: how long a command takes before it does its work.

    python tests/benchmarks/bench_cli_start.py [--repeat 10]

Each command runs --repeat times as a fresh process, the commands alternating; prints p50 and max.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

COMMANDS = {
    "hil --help": ["--help"],
    "hil simulate --help": ["simulate", "--help"],
    "hil demo --help": ["demo", "--help"],
    "hil simulate --duration 0.01": ["simulate", "--duration", "0.01"],
    "python -c pass": None,
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=10)
    args = ap.parse_args()
    walls: dict[str, list[float]] = {k: [] for k in COMMANDS}
    for _ in range(args.repeat):
        for name, argv in COMMANDS.items():
            cmd = [sys.executable, "-c", "pass"] if argv is None else [sys.executable, "-m", "hil", *argv]
            t = time.perf_counter()
            subprocess.run(cmd, capture_output=True, check=True)
            walls[name].append(time.perf_counter() - t)
    for name, w in walls.items():
        print(f"{name:32s} p50 {statistics.median(w) * 1e3:6.0f} ms  max {max(w) * 1e3:6.0f} ms")


if __name__ == "__main__":
    main()
