"""A soak: a long real-time `hil demo` with a CAN log and telemetry, and what it must keep true.

    python tests/benchmarks/soak.py [--duration 600] [--out DIR]

Reports, as one JSON object on the last line:
  - the frames in the CAN log against those the nodes counted as sent, per message (nothing may
    be missing from the log);
  - each node's resident memory at 1 minute and near the end;
  - the sizes of the CAN log, the recording and the records;
  - deadline misses by kind, and watchdog trips outside stalls (expected 0: a trip in which
    neither node skipped steps or periods within 50 ms is the product's own). Stalls of both kinds
    count: a hypervisor that takes the CPU without accounting steal time looks, from inside, like
    the loop's own work (hil.timing.stall_record).
tests/test_soak.py runs the same checks for 60 s in CI.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import can  # noqa: E402

from hil.bus.codec import load_database  # noqa: E402

STALL_MARGIN_S = 0.05


def _children(pid: int) -> dict[str, int]:
    """The node processes of a demo: {"plant": pid, "controller": pid}."""
    out = subprocess.run(["ps", "--ppid", str(pid), "-o", "pid=,args="], capture_output=True, text=True).stdout
    found = {}
    for line in out.splitlines():
        cpid, _, args = line.strip().partition(" ")
        for kind in ("plant", "controller"):
            if f" hil {kind} " in args:
                found[kind] = int(cpid)
    return found


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def in_stall(t: float, plant: dict, controller: dict) -> bool:
    """Whether either node skipped steps or periods within STALL_MARGIN_S of time t."""
    spans = []
    for kind in ("host_stalls_s", "own_stalls_s"):
        spans += [(a, b) for a, b in plant.get(kind) or []]
        spans += [(t_end - n * 2.5e-3, t_end) for t_end, n in controller.get(kind) or []]
    return any(a - STALL_MARGIN_S <= t <= b + STALL_MARGIN_S for a, b in spans)


def soak(duration: float, out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    log, rrd, summaries = out / "soak.blf", out / "soak.rrd", out / "summaries"
    env = dict(os.environ, CI="1")
    with open(out / "demo.out", "w") as so, open(out / "demo.err", "w") as se:
        demo = subprocess.Popen([sys.executable, "-m", "hil", "demo", "--duration", repr(duration),
                                 "--can-log", str(log), "--rerun", f"save={rrd}", "--summary-dir", str(summaries)],
                                stdout=so, stderr=se, env=env, cwd=out)
    rss: dict[str, dict[str, float | None]] = {"plant": {}, "controller": {}}
    t0 = time.monotonic()
    try:
        marks = [("at_1_min", min(60.0, duration / 2)), ("near_end", max(duration - 5.0, duration * 0.9))]
        pids: dict[str, int] = {}
        while demo.poll() is None:
            time.sleep(0.5)
            pids = pids or _children(demo.pid)
            elapsed = time.monotonic() - t0 - 1.5  # the nodes start about 1.5 s after the demo
            for name, at in marks:
                if elapsed >= at and name not in rss["plant"]:
                    for kind, pid in pids.items():
                        rss[kind][name] = rss_mb(pid)
    finally:
        if demo.poll() is None:
            demo.kill()
        demo.wait()
    rep = {k: json.loads((summaries / f"{k}.json").read_text()) for k in ("plant", "controller")}
    db = load_database()
    names = {m.frame_id: m.name for m in db.messages}
    logged = Counter()
    with can.LogReader(str(log)) as reader:
        for msg in reader:
            logged[names.get(msg.arbitration_id, hex(msg.arbitration_id))] += 1
    sent = {**rep["plant"]["bus"]["sent"], **rep["controller"]["bus"]["sent"]}
    p, c = rep["plant"], rep["controller"]
    trips_outside = [t for t in p["watchdog_trips"] if not in_stall(t["t"], p, c)]
    failsafes_outside = [t for t, s in c["state_changes"] if s == "FailSafe" and not in_stall(t, p, c)]
    return {
        "duration_s": duration,
        "demo_exit": demo.returncode,
        "missing_from_log": {n: sent[n] - logged.get(n, 0) for n in sent},
        "logged": dict(logged), "sent": sent,
        "rss_mb": rss,
        "file_bytes": {f.name: f.stat().st_size for f in (log, rrd, *sorted(summaries.glob("*.npz"))) if f.exists()},
        "deadline_misses": p["deadline_misses"], "control_periods": p["control_periods"],
        "deadline_misses_by_kind": p["deadline_misses_by_kind"],
        "watchdog_trips": len(p["watchdog_trips"]), "watchdog_trips_outside_stalls": trips_outside,
        "controller_failsafes_outside_stalls": failsafes_outside,
        "rejected": {k: r["bus"]["rejected_total"] for k, r in rep.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--out", type=Path, default=None, help="keep the log, recording and summaries here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        result = soak(args.duration, args.out or Path(d))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
