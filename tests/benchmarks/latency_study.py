"""How a transport delay between sample and command changes the paper's tracking: lockstep runs of
`hil demo --lockstep --latency L` for several L, deterministic, side by side.

    python tests/benchmarks/latency_study.py [--latency-ms 0 0.1 0.5 1 2.5 5 10 20] [--scenario paper-constant]

Each command takes effect L after the sample it answers, inside the plant step (the RK4 step
split there). Prints RMS and max tracking error of both periods of x_d and the u range, one row
per latency, as the table `hil simulate` prints. Not a test: a study, deterministic on any machine.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from hil.metrics import compute_metrics, format_table  # noqa: E402
from hil.record import RunRecord  # noqa: E402
from hil.scenario import load_scenario  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--latency-ms", type=float, nargs="+", default=[0, 0.1, 0.5, 1, 2.5, 5, 10, 20])
    ap.add_argument("--scenario", default="paper-constant")
    args = ap.parse_args()
    period = load_scenario(args.scenario).trajectory().period_s
    metrics = []
    with tempfile.TemporaryDirectory() as d:
        for ms in args.latency_ms:
            csv = Path(d) / f"{ms}.csv"
            run = subprocess.run([sys.executable, "-m", "hil", "demo", "--lockstep", "--latency", repr(ms),
                                  "--scenario", args.scenario, "--rerun", "off", "--export", str(csv)],
                                 capture_output=True, text=True)
            if run.returncode != 0:
                print(f"latency {ms:g} ms: the run failed: {run.stderr.strip()[-300:]}")
                continue
            record = RunRecord.read_csv(csv)
            metrics.append(compute_metrics(record, period, label=f"{args.scenario}, latency {ms:g} ms"))
            print(f"latency {ms:g} ms done", file=sys.stderr)
    print(format_table(metrics))


if __name__ == "__main__":
    main()
