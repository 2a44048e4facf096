"""Helpers of the bus tests (tests/test_hil_*.py): real ``hil`` processes on the default bus.

Every process gets ``CI=1`` (no telemetry analytics) and ``--rerun off``; every bus is the
project's interface-local udp_multicast group on a fresh port, so no frame leaves the host and no
two runs hear each other. Processes are started in their own session and killed with their whole
group when a test ends, whatever happened.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np

from hil.bus.config import INTERFACE_LOCAL_GROUP, UDP_MULTICAST, BusConfig, fresh_port, open_bus

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "dbc" / "ehs_hil.dbc"
HIL = [sys.executable, "-m", "hil"]
RERUN_OFF = ["--rerun", "off"]


def env() -> dict[str, str]:
    e = dict(os.environ, CI="1", RERUN_ANALYTICS="0", PYTHONUNBUFFERED="1")
    for key in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_CONFIG", "CAN_BITRATE"):
        e.pop(key, None)  # the default bus, whatever the caller's python-can configuration says
    return e


def bus_config(port: int) -> BusConfig:
    return BusConfig(UDP_MULTICAST, INTERFACE_LOCAL_GROUP, {"port": port})


def bus_args(port: int) -> list[str]:
    return ["--bus", f"{UDP_MULTICAST}:{INTERFACE_LOCAL_GROUP}", "--bus-option", f"port={port}"]


def default_signals() -> None:
    """In a child before exec: SIGINT as a terminal would deliver it, whatever this suite inherited
    (a shell that starts the suite in the background hands it SIGINT ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL the process group of ``proc`` (its session leader) unless ``proc`` has been reaped.

    Only while the leader is unreaped is its PID, the group's ID, sure to be still ours. The
    children of a reaped ``hil demo`` stop by themselves (they watch their parent).
    """
    if proc.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(10)


class Run:
    """A finished command: status, output and the wall time it took."""

    def __init__(self, args, returncode, stdout, stderr, wall_s):
        self.args, self.returncode, self.stdout, self.stderr, self.wall_s = args, returncode, stdout, stderr, wall_s

    def __repr__(self) -> str:
        return (f"Run({' '.join(map(str, self.args[2:]))!r}, rc={self.returncode}, {self.wall_s:.1f} s)\n"
                f"--- stdout\n{self.stdout}\n--- stderr\n{self.stderr}")


def run_hil(args, timeout: float) -> Run:
    """Run ``hil ARGS`` to completion (its own session; the group is killed after ``timeout``)."""
    cmd = [*HIL, *map(str, args)]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env(),
                            cwd=ROOT, start_new_session=True, preexec_fn=default_signals)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        kill_group(proc)
        out, err = proc.communicate()
        what = " ".join(map(str, args))
        raise AssertionError(f"hil {what} did not finish within {timeout} s\n{out}\n{err}") from None
    finally:
        kill_group(proc)
    return Run(cmd, proc.returncode, out, err, time.monotonic() - t0)


def start_hil(args, stdout, stderr, sigint_ignored: bool = False) -> subprocess.Popen:
    """Start ``hil ARGS`` in its own session, output to the given files; ``sigint_ignored``: as a
    non-interactive shell starts a background job, with SIGINT ignored."""
    setup = (lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if sigint_ignored else default_signals
    return subprocess.Popen([*HIL, *map(str, args)], stdin=subprocess.DEVNULL, stdout=stdout, stderr=stderr,
                            env=env(), cwd=ROOT, start_new_session=True, preexec_fn=setup)


class Node:
    """One ``hil plant|controller`` process started with ``--sync-stdin`` (the start handshake of hil demo)."""

    def __init__(self, kind: str, port: int, duration: float, out_dir: Path, extra=()) -> None:
        self.kind = kind
        self.summary_path = out_dir / f"{kind}.json"
        self.step_log_path = out_dir / f"{kind}.npz"
        self.stderr_path = out_dir / f"{kind}.stderr"
        self._stderr = open(self.stderr_path, "w")  # noqa: SIM115 - open while the process runs
        self.proc = subprocess.Popen(
            [*HIL, kind, "--duration", str(duration), *bus_args(port), "--summary", str(self.summary_path),
             "--step-log", str(self.step_log_path), "--sync-stdin", *RERUN_OFF, *map(str, extra)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr, text=True, env=env(), cwd=ROOT,
            start_new_session=True, preexec_fn=default_signals)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait_ready(self, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            assert remaining > 0, f"{self.kind} did not print 'ready' within {timeout} s: {self.stderr()}"
            ready, _, _ = select.select([self.proc.stdout], [], [], remaining)
            if ready:
                line = self.proc.stdout.readline()
                assert line, f"{self.kind} exited before it was ready (status {self.proc.wait()}): {self.stderr()}"
                if line.strip() == "ready":
                    return

    def start(self, at: float | None) -> None:
        """Start the node's loop at clock time ``at`` (the plant's sim time 0, the timer's first
        tick), or when it has read the line (None)."""
        self.proc.stdin.write("now\n" if at is None else f"{at!r}\n")
        self.proc.stdin.flush()

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout)

    def stderr(self) -> str:
        if not self._stderr.closed:
            self._stderr.flush()
        return self.stderr_path.read_text()

    def summary(self) -> dict:
        return json.loads(self.summary_path.read_text())

    def step_log(self) -> dict[str, np.ndarray]:
        return dict(np.load(self.step_log_path))

    def kill(self) -> None:
        kill_group(self.proc)
        self._stderr.close()


def start_pair(port: int, duration: float, out_dir: Path, plant_args=(), controller_args=(),
               delay_s: float = 0.3, controller_at: float | None = None) -> tuple[Node, Node, float]:
    """Controller and plant on ``port``; the controller starts at once on its own clock (or at
    ``controller_at`` after the plant's start), the plant ``delay_s`` later. Returns (controller,
    plant, the plant's start time: its sim time 0)."""
    ctrl = Node("controller", port, duration, out_dir, controller_args)
    plant = Node("plant", port, duration, out_dir, plant_args)
    try:
        ctrl.wait_ready()
        plant.wait_ready()
        epoch = time.perf_counter() + delay_s
        ctrl.start(None if controller_at is None else epoch + controller_at)
        plant.start(epoch)
    except BaseException:
        ctrl.kill()
        plant.kill()
        raise
    return ctrl, plant, epoch


def sleep_until(t_perf: float) -> None:
    while (left := t_perf - time.perf_counter()) > 0:
        time.sleep(min(left, 0.05))


def read_csv(path: Path) -> dict[str, np.ndarray]:
    data = np.genfromtxt(path, delimiter=",", names=True)
    return {name: data[name] for name in data.dtype.names}


def rms_error(rec: dict[str, np.ndarray], t0: float, t1: float) -> float:
    """RMS of x - x_d over t0 <= t < t1 (NaN rows, e.g. booting, left out)."""
    m = (rec["t"] >= t0) & (rec["t"] < t1)
    e = rec["x"][m] - rec["x_d"][m]
    e = e[np.isfinite(e)]
    assert e.size, f"no samples in {t0}..{t1} s"
    return math.sqrt(float(np.mean(e * e)))


def load_summaries(run_dir: Path) -> dict[str, dict]:
    return {kind: json.loads((run_dir / f"{kind}.json").read_text()) for kind in ("plant", "controller")}


def codec_counts(summary: dict) -> dict[str, int]:
    return summary["bus"]["codec"]


def demo_port(stdout: str) -> int:
    """The port a demo ran on, from its summary line ``... bus udp_multicast:... (port N)``."""
    import re

    m = re.search(r"\(port (\d+)\)", stdout)
    assert m, stdout
    return int(m.group(1))


def drain(bus: can.BusABC, into: list) -> None:
    """Receive everything already queued, without waiting."""
    while (msg := bus.recv(0.0)) is not None:
        into.append(msg)


def next_frame(bus: can.BusABC, frame_id: int, into: list, timeout: float = 2.0) -> can.Message:
    """Queue drained, then the next frame with ``frame_id``: one sent just now."""
    drain(bus, into)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = bus.recv(0.05)
        if msg is None:
            continue
        into.append(msg)
        if msg.arbitration_id == frame_id and not msg.is_extended_id:
            return msg
    raise AssertionError(f"no frame 0x{frame_id:x} within {timeout} s")


def host_stall_near(summary: dict, t0: float, t1: float, margin: float = 0.02, kinds=("host_stalls_s",)) -> bool:
    """Whether the node's summary shows its host held it up (its loop thread did not run: see
    hil.timing.stall_record) between t0 and t1 of its time, give or take ``margin``."""
    spans = []
    for kind in kinds:
        if summary["node"] == "plant":
            spans += [tuple(s) for s in summary[kind]]
        else:
            spans += [(t - n * 2.5e-3, t) for t, n in summary[kind]]
    return any(a - margin <= t1 and t0 <= b + margin for a, b in spans)


def stall_near(summary: dict, t0: float, t1: float, margin: float = 0.02) -> bool:
    """Whether the node recorded a stall of either kind between t0 and t1. A stall in which the
    loop thread's clock ran is its own work or a hypervisor that took the CPU without the guest
    kernel knowing (this VM accounts no steal time): from inside, the two look the same."""
    return host_stall_near(summary, t0, t1, margin, ("host_stalls_s", "own_stalls_s"))


def excused_trips(plant: dict, controller: dict | None) -> list[dict]:
    """The plant's watchdog trips that a stall of either node explains: the controller's
    silence of 10 ms fell in one (its reference time runs at most 2 ms behind the plant's)."""
    out = []
    for trip in plant["watchdog_trips"]:
        t1, t0 = trip["t"], trip["t"] - trip["since_last_command_ms"] * 1e-3
        if stall_near(plant, t0, t1) or (controller is not None and stall_near(controller, t0, t1)):
            out.append(trip)
    return out


def excused_failsafes(plant: dict | None, controller: dict) -> list[float]:
    """The controller's fail-safe times that a stall of either node explains (no sample for
    its 4 periods, 10 ms, before it)."""
    out = []
    for t, state in controller["state_changes"]:
        if state == "FailSafe" and (stall_near(controller, t - 0.0125, t) or
                                    (plant is not None and stall_near(plant, t - 0.0125, t))):
            out.append(t)
    return out


def pid_alive(pid: int) -> bool:
    """Whether a process exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


def child_pids(ppid: int) -> dict[int, str]:
    out = subprocess.run(["ps", "--ppid", str(ppid), "-o", "pid=,args="], capture_output=True, text=True).stdout
    result = {}
    for line in out.strip().splitlines():
        pid, _, args = line.strip().partition(" ")
        result[int(pid)] = args
    return result


__all__ = [
    "ROOT",
    "DBC",
    "HIL",
    "RERUN_OFF",
    "env",
    "default_signals",
    "bus_config",
    "bus_args",
    "fresh_port",
    "open_bus",
    "kill_group",
    "run_hil",
    "start_hil",
    "Node",
    "start_pair",
    "sleep_until",
    "read_csv",
    "rms_error",
    "load_summaries",
    "codec_counts",
    "demo_port",
    "drain",
    "next_frame",
    "host_stall_near",
    "stall_near",
    "excused_trips",
    "excused_failsafes",
    "pid_alive",
    "child_pids",
]
