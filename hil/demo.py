"""``hil demo``: plant and controller as two OS processes on a fresh channel of one bus.

The parent starts both nodes (``python -m hil plant|controller``) and waits until each has opened
the bus. Then it tells the controller to start, then the plant, each on its own clock at whatever
phase that gives: the nodes share no time grid, as a plant and real firmware would not. It waits
for them, stops them cleanly (SIGTERM, then SIGKILL) on failure, timeout or Ctrl-C, and joins
their step logs into one run record by the sample each command was computed from
(:mod:`hil.join`). Optionally it records every frame on the bus with python-can's writers
(``--can-log``).

Children also watch their parent: if the parent dies they stop themselves, so no orphan survives.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import selectors
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from .bus.config import BusConfig, open_bus, with_fresh_port
from .bus.faults import FaultSpec
from .demo_faults import ProcessFaults
from .errors import BusConfigError, HilError
from .join import join_step_logs, plant_tracking_rms, reference_offset
from .nodes.runner import NOW
from .record import RunRecord
from .scenario import Scenario

LOG = logging.getLogger(__name__)

NODES = ("controller", "plant")  # start order: the listener first
READY_TIMEOUT_S = 60.0
STOP_GRACE_S = 5.0


@dataclass
class DemoOptions:
    scenario: Scenario
    scenario_ref: str
    duration_s: float
    bus: BusConfig
    allow_network: bool = False
    lockstep: bool = False
    law: str | None = None  # None: the scenario's
    dbc: Path | None = None  # None: the shipped catalogue
    progress: object = None  # called with the seconds since the nodes started, while they run
    busy_poll: bool = True  # the nodes spin briefly on the bus while waiting for a reply
    realtime_priority: bool = False
    pin: bool = False  # each node's loop on a CPU of its own (the first two this process may use)
    can_log: Path | None = None
    telemetry_args: list[str] = field(default_factory=list)
    extra_plant_args: list[str] = field(default_factory=list)
    extra_controller_args: list[str] = field(default_factory=list)
    process_faults: list[FaultSpec] = field(default_factory=list)  # kill, stop, restart (hil.demo_faults)
    run_dir: Path | None = None


@dataclass
class DemoResult:
    summaries: dict[str, dict]
    exit_status: dict[str, int | None]
    record: RunRecord | None
    bus: BusConfig
    wall_time_s: float
    can_log: Path | None = None
    can_log_frames: int = 0
    failures: list[str] = field(default_factory=list)
    interrupted: bool = False
    plant_tracking_rms_m: float | None = None  # the plant's step log at every step, over the run record's span
    process_faults: list[dict] = field(default_factory=list)  # what hil.demo_faults did, and when

    @property
    def ok(self) -> bool:
        return not self.failures and not self.interrupted


class _CanLogger:
    """Every frame on the bus into a python-can writer chosen by the file extension."""

    def __init__(self, bus_cfg: BusConfig, path: Path, allow_network: bool) -> None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = can.Logger(str(path))
        except (ValueError, OSError) as exc:
            raise HilError(f"cannot record the bus to {path}: {exc}") from None
        self.path = path
        self.bus = open_bus(bus_cfg, allow_network=allow_network)
        self.frames = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="can-log", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.1)
            except (can.CanError, OSError) as exc:
                LOG.warning("CAN log: receive failed: %s", exc)
                continue
            if msg is not None:
                self.writer.on_message_received(msg)
                self.frames += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.writer.stop()
        self.bus.shutdown()


def _node_command(kind: str, opts: DemoOptions, run_dir: Path, duration_s: float | None = None) -> list[str]:
    duration_s = opts.duration_s if duration_s is None else duration_s
    cmd = [sys.executable, "-m", "hil", kind, "--scenario", opts.scenario_ref, "--duration", repr(duration_s),
           *opts.bus.to_args(allow_network=opts.allow_network),
           "--summary", str(run_dir / f"{kind}.json"), "--step-log", str(run_dir / f"{kind}.npz"),
           "--sync-stdin", "--parent-pid", str(os.getpid()), *opts.telemetry_args]
    if opts.lockstep:
        cmd.append("--lockstep")
    cmd.append("--busy-poll" if opts.busy_poll else "--no-busy-poll")
    if opts.realtime_priority:
        cmd.append("--realtime-priority")
    if opts.pin:
        cmd += ["--cpu", str(pin_cpus()[NODES.index(kind)])]
    if kind == "controller" and opts.law is not None:
        cmd += ["--law", opts.law]
    if opts.dbc is not None:
        cmd += ["--dbc", str(opts.dbc)]
    cmd += opts.extra_plant_args if kind == "plant" else opts.extra_controller_args
    return cmd


def pin_cpus() -> list[int]:
    """The CPUs ``--pin`` gives the controller and the plant: the first two this process may use."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if len(cpus) < 2:
        raise HilError(f"--pin needs two CPUs, and this process may use {len(cpus) or 'an unknown number of'}")
    return cpus[:2]


def _spawn(cmd: list[str]) -> subprocess.Popen:
    # A node starts with SIGINT and SIGTERM blocked and unblocks them once its handlers are in
    # place: a Ctrl-C while it is still importing stops it cleanly, without a KeyboardInterrupt
    # traceback (a signal that came meanwhile is delivered then). The block covers only the spawn
    # in this thread; a Ctrl-C meanwhile is delivered right after it.
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, (signal.SIGINT, signal.SIGTERM))
    try:
        return subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def _start(proc: subprocess.Popen) -> None:
    proc.stdin.write(f"{NOW}\n")
    proc.stdin.flush()


def _respawn(kind: str, opts: DemoOptions, run_dir: Path, at_s: float) -> subprocess.Popen:
    """A fresh node process for the rest of the run (``restart:NODE@T``)."""
    proc = _spawn(_node_command(kind, opts, run_dir, duration_s=max(opts.duration_s - at_s, 0.1)))
    if _wait_ready({kind: proc}, READY_TIMEOUT_S) is None:
        threading.Thread(target=_forward, args=(kind, proc.stdout), daemon=True).start()
        _start(proc)
    return proc


def _stop(procs: dict[str, subprocess.Popen], sig=signal.SIGTERM) -> None:
    for p in procs.values():
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(sig)
    deadline = time.monotonic() + STOP_GRACE_S
    for p in procs.values():
        try:
            p.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _wait_ready(procs: dict[str, subprocess.Popen], timeout: float) -> str | None:
    """Wait for each child's READY line; the name of one that failed, else None."""
    sel = selectors.DefaultSelector()
    for name, p in procs.items():
        sel.register(p.stdout, selectors.EVENT_READ, name)
    waiting = set(procs)
    deadline = time.monotonic() + timeout
    try:
        while waiting:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return sorted(waiting)[0]
            for key, _ in sel.select(remaining):
                name = key.data
                line = key.fileobj.readline()
                if not line:
                    return name  # exited before it was ready
                if line.strip() == "ready":
                    waiting.discard(name)
                    sel.unregister(key.fileobj)
    finally:
        sel.close()
    return None


def _forward(kind: str, stream) -> None:
    """Pass on whatever a child prints after it is ready, so its pipe never fills up."""
    for line in stream:
        print(f"{kind}: {line.rstrip()}", file=sys.stderr)


def run_record_from_step_logs(run_dir: Path, summaries: dict[str, dict], scenario: Scenario,
                  label: str) -> tuple[RunRecord | None, float | None]:
    """The run record (the columns of ``hil simulate``) from both nodes' step logs, joined by the
    sample each command was computed from (see :mod:`hil.join`), and the RMS tracking error of
    the plant's own step log at every plant step over the same span."""
    try:
        c = dict(np.load(run_dir / "controller.npz"))
        p = dict(np.load(run_dir / "plant.npz"))
    except (OSError, ValueError):
        return None, None
    if len(c["t"]) == 0 or len(p["t"]) == 0 or set(summaries) != {"plant", "controller"}:
        return None, None
    offset = reference_offset(summaries["plant"], summaries["controller"])
    record = join_step_logs(p, c, offset, scenario.trajectory(), label)
    if not len(record):
        return record, None
    span = (record["t"][0], record["t"][-1] + scenario.control_dt)
    return record, plant_tracking_rms(p, offset, scenario.trajectory(), *span)


def run_demo(opts: DemoOptions) -> DemoResult:
    if opts.bus.interface == "virtual":
        raise BusConfigError("the virtual bus does not cross processes, and hil demo runs two: use the default "
                             "udp_multicast bus, or socketcan:vcan0")
    if opts.pin:
        pin_cpus()  # refused before anything starts
    bus = with_fresh_port(opts.bus)  # a channel of its own: two runs on one host never hear each other
    opts.bus = bus
    own_dir = opts.run_dir is None
    run_dir = Path(tempfile.mkdtemp(prefix="hil-demo-")) if own_dir else opts.run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    for kind in NODES:  # a summary left by an earlier run must not pass for this run's
        for suffix in (".json", ".npz"):
            (run_dir / f"{kind}{suffix}").unlink(missing_ok=True)
    procs: dict[str, subprocess.Popen] = {}
    faults = ProcessFaults(opts.process_faults)
    logger = None
    failures: list[str] = []
    interrupted = False
    t0 = time.monotonic()
    try:
        if opts.can_log is not None:
            logger = _CanLogger(bus, opts.can_log, opts.allow_network)
        # The nodes start with SIGINT and SIGTERM blocked and unblock them once their handlers are
        # in place: a Ctrl-C while they are still importing stops them cleanly, without a
        # KeyboardInterrupt traceback (a signal that came meanwhile is delivered then). The block
        # covers only the spawn in this thread; a Ctrl-C meanwhile is delivered right after it.
        for kind in NODES:
            procs[kind] = _spawn(_node_command(kind, opts, run_dir))
        failed = _wait_ready(procs, READY_TIMEOUT_S)
        for kind, p in procs.items():
            threading.Thread(target=_forward, args=(kind, p.stdout), daemon=True).start()
        if failed is not None:
            failures.append(f"{failed}: did not start (see its messages above)")
        else:
            for kind in NODES:  # the controller first: it listens before the plant's first sample
                _start(procs[kind])
            faults.started()
            budget = opts.duration_s * (4.0 if opts.lockstep else 1.0) + 30.0
            started = time.monotonic()
            deadline = started + budget
            while any(p.poll() is None for p in procs.values()):
                if opts.progress is not None:
                    opts.progress(time.monotonic() - started)
                if any(p.poll() not in (None, 0) for k, p in procs.items() if k not in faults.dead):
                    break  # one failed: stop the other
                if time.monotonic() > deadline:
                    failures.append(f"the run did not finish within {budget:.0f} s")
                    break
                faults.tick(procs, lambda kind, at: _respawn(kind, opts, run_dir, at))
                time.sleep(0.01 if faults.specs else 0.05)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        faults.resume_all()
        if procs:
            _stop(procs)
        if logger is not None:
            logger.close()
    wall = time.monotonic() - t0
    summaries: dict[str, dict] = {}
    status = {k: p.returncode for k, p in procs.items()}
    for kind in procs:
        try:
            summaries[kind] = json.loads((run_dir / f"{kind}.json").read_text())
        except (OSError, ValueError):
            if kind not in faults.dead:
                failures.append(f"{kind}: exited with status {status[kind]} and left no summary")
            continue
        if status[kind] not in (0, None) and not interrupted:
            err = summaries[kind].get("error") or f"exit status {status[kind]}"
            failures.append(f"{kind}: {err}")
    label = opts.scenario.name + (" (lockstep)" if opts.lockstep else " (real time)")
    record, plant_rms = run_record_from_step_logs(run_dir, summaries, opts.scenario, label)
    if own_dir:
        for f in run_dir.iterdir():
            f.unlink()
        run_dir.rmdir()
    return DemoResult(summaries, status, record, bus, wall, opts.can_log, logger.frames if logger else 0,
                      list(dict.fromkeys(failures)), interrupted, plant_rms, faults.done)
