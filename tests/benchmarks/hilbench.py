"""What the HIL benchmarks share: a `hil demo` run for its summaries, the raw round trip of the bus,
and how noisy the host is. Not a test, not product code: tests/benchmarks only."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))
os.environ.setdefault("CI", "1")

from hil.bus.config import parse_bus_spec  # noqa: E402
from hil.demo import DemoOptions, run_demo  # noqa: E402
from hil.scenario import load_scenario  # noqa: E402
from hil.telemetry import TelemetrySession  # noqa: E402


def demo(duration: float, lockstep: bool, fifo: bool, telemetry: bool = False, ab_s: float | None = None,
         sink: str = "save", plant_args: list[str] = (), controller_args: list[str] = (), pin: bool = False) -> dict:
    """One `hil demo`; its node summaries. With ``telemetry``, to ``sink``: ``save`` as `hil demo
    --rerun save=` does (each node writes a part, merged after the run), ``serve`` to a gRPC server
    and web viewer on 127.0.0.1 that no browser watches; every node summary has the CPU of each
    thread (the ab_windows observer); ``ab_s``: telemetry in alternate windows of ``ab_s`` too.
    ``plant_args``, ``controller_args``: node options (``--trigger timer``, ...);
    ``pin``: each node's loop on a CPU of its own (`hil demo --pin`)."""
    scenario = load_scenario("paper-constant")
    observe = {"HIL_LOOP_OBSERVER": "ab_windows:observer", "HIL_AB_PERIOD_S": "" if ab_s is None else repr(ab_s),
               "PYTHONPATH": os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")])}
    saved = {k: os.environ.get(k) for k in observe}
    os.environ.update(observe)  # the nodes demo starts inherit it
    try:
        return _demo(scenario, duration, lockstep, fifo, telemetry, sink, plant_args, controller_args, pin)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _demo(scenario, duration, lockstep, fifo, telemetry, sink, plant_args, controller_args, pin) -> dict:
    with tempfile.TemporaryDirectory() as d:
        sinks = ([f"save={d}/run.rrd"] if sink == "save" else [sink]) if telemetry else ["off"]
        with TelemetrySession(sinks, notify=lambda m: None) as session:
            opts = DemoOptions(scenario=scenario, scenario_ref="paper-constant", duration_s=duration,
                               bus=parse_bus_spec(None), lockstep=lockstep, realtime_priority=fifo, pin=pin,
                               telemetry_args=session.child_args(), run_dir=Path(d),
                               extra_plant_args=list(plant_args), extra_controller_args=list(controller_args))
            res = run_demo(opts)
    if not res.ok:
        raise SystemExit(f"demo failed: {res.failures}")
    return res.summaries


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



def us(v) -> str:
    return "n/a" if v is None else f"{v * 1e6:.0f} us"



def median(values: list[float]) -> float:
    values = sorted(values)
    return values[len(values) // 2]
