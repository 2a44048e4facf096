"""Round-trip time between two processes over the default bus configuration (fresh port).

The parent sends a ping frame on each tick of a 400 Hz pacer and waits for the echo process's pong;
RTT is measured with perf_counter from before send() to the matching pong. udp_multicast hands a
sender its own frames back, so both sides filter by arbitration ID.

Usage: python tests/benchmarks/bench_bus_roundtrip.py [N=4000] [--rate HZ] [--fifo] [--poll]
           [--bus SPEC] [--bus-option K=V] [--allow-network]
Prints p50/p99/max and, as the last line, one JSON object for other scripts.
Not a test: the figures depend on the machine and on VM stalls.
"""

from __future__ import annotations

import argparse
import json
import struct
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import can  # noqa: E402

from hil.bus.args import add_bus_arguments, bus_config_from_args  # noqa: E402
from hil.bus.config import open_bus, with_fresh_port  # noqa: E402
from hil.errors import HilError  # noqa: E402
from hil.timing import Pacer, TimingStats, try_realtime_priority  # noqa: E402

PING, PONG, STOP = 0x7A0, 0x7A1, 0x7A2
WARMUP = 20


def echo(ns: argparse.Namespace) -> int:
    """Child: answer every ping with a pong carrying the same payload, until STOP."""
    if ns.fifo:
        try_realtime_priority(10)
    cfg = bus_config_from_args(ns)
    bus = open_bus(cfg, allow_network=ns.allow_network)
    print("ready", flush=True)
    give_up = time.monotonic() + 30.0
    try:
        while True:
            msg = bus.recv(timeout=0.0 if ns.poll else 30.0)
            if msg is None:
                if not ns.poll or time.monotonic() > give_up:
                    return 2  # parent gone
                continue
            give_up = time.monotonic() + 30.0
            if msg.arbitration_id == PING:
                bus.send(can.Message(arbitration_id=PONG, data=msg.data, is_extended_id=False))
            elif msg.arbitration_id == STOP:
                return 0
    finally:
        bus.shutdown()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("n", nargs="?", type=int, default=4000, help="round trips (default 4000)")
    ap.add_argument("--rate", type=float, default=400.0, help="ping rate in Hz (default 400)")
    ap.add_argument("--timeout", type=float, default=0.02, help="pong timeout in s (default 0.02)")
    ap.add_argument("--fifo", action="store_true", help="try SCHED_FIFO in both processes")
    ap.add_argument("--poll", action="store_true",
                    help="busy-poll recv(timeout=0) in both processes instead of blocking")
    ap.add_argument("--echo", action="store_true", help=argparse.SUPPRESS)
    add_bus_arguments(ap)
    ns = ap.parse_args(argv)
    if ns.echo:
        return echo(ns)

    try:
        cfg = with_fresh_port(bus_config_from_args(ns))
        bus = open_bus(cfg, allow_network=ns.allow_network)
    except HilError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    child_args = [sys.executable, __file__, "--echo", *cfg.to_args(allow_network=ns.allow_network)]
    child_args += ["--fifo"] * ns.fifo + ["--poll"] * ns.poll
    child = subprocess.Popen(child_args, stdout=subprocess.PIPE, text=True)
    fifo = try_realtime_priority(10) if ns.fifo else False
    rtt = TimingStats()
    lost = late_pongs = 0
    try:
        line = child.stdout.readline()
        if line.strip() != "ready":
            print(f"error: echo process did not start ({line!r})", file=sys.stderr)
            return 1
        pacer = Pacer(1.0 / ns.rate)
        total = WARMUP + ns.n
        for seq in range(total):
            pacer.wait()
            payload = struct.pack("<I", seq)
            t0 = time.perf_counter()
            bus.send(can.Message(arbitration_id=PING, data=payload, is_extended_id=False))
            deadline = t0 + ns.timeout
            while True:
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    if seq >= WARMUP:
                        lost += 1
                    break
                msg = bus.recv(timeout=0.0 if ns.poll else remaining)
                if msg is None or msg.arbitration_id != PONG:
                    continue
                if bytes(msg.data) == payload:
                    if seq >= WARMUP:
                        rtt.add(time.perf_counter() - t0)
                    break
                late_pongs += 1  # answer to an earlier, timed-out ping
        bus.send(can.Message(arbitration_id=STOP, data=b"", is_extended_id=False))
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        bus.shutdown()

    s = rtt.summary()
    us = {k: (None if s[k] is None else s[k] * 1e6) for k in ("p50", "p99", "max", "mean", "min")}
    print(f"bus: {cfg.describe()}  rate: {ns.rate:g} Hz  round trips: {ns.n}  "
          f"SCHED_FIFO: {'yes' if fifo else 'no'}  recv: {'busy-poll' if ns.poll else 'blocking'}")
    if s["count"]:
        print(f"RTT p50 {us['p50']:.1f} µs   p99 {us['p99']:.1f} µs   max {us['max']:.1f} µs   "
              f"mean {us['mean']:.1f} µs   min {us['min']:.1f} µs   p99/p50 "
              f"{us['p99'] / us['p50']:.1f}x")
    print(f"lost {lost} (timeout {ns.timeout * 1e3:g} ms), late pongs {late_pongs}, "
          f"pacer missed periods {pacer.missed}, pacer lateness {pacer.stats.format_us()}")
    print(json.dumps({
        "bench": "bus_roundtrip", "bus": cfg.describe(), "interface": cfg.interface,
        "channel": cfg.channel, "rate_hz": ns.rate, "n": ns.n, "received": s["count"],
        "lost": lost, "late_pongs": late_pongs, "missed_periods": pacer.missed,
        "sched_fifo": fifo, "poll": ns.poll, "rtt_p50_us": us["p50"], "rtt_p99_us": us["p99"],
        "rtt_max_us": us["max"], "rtt_mean_us": us["mean"], "rtt_min_us": us["min"],
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
