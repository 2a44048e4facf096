"""Process faults of ``hil demo``: a node killed, stopped for a while, or restarted, at a time of the run.

- ``kill:NODE@T``: SIGKILL. The other node runs on to its end; the killed one leaves no summary.
- ``stop:NODE@T:MS``: SIGSTOP, then SIGCONT MS later, as a node that the host froze.
- ``restart:NODE@T``: SIGKILL, then a fresh process of the node for the rest of the run, which
  must rejoin. A restarted controller boots and starts its reference again at its first sample,
  as rebooted firmware does. The other node's E2E check rejects the fresh node's first frame of
  each message as a counter gap and accepts the sequence from its second (the receiver
  re-synchronises when a frame continues from the rejected one).

T is in seconds from the plant's start, its sim time to within a few milliseconds. Real time only.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from .bus.faults import FaultSpec
from .nodes.base import START_LEAD_S


@dataclass
class ProcessFaults:
    specs: list[FaultSpec]
    done: list[dict] = field(default_factory=list)  # what was done, and when
    dead: set[str] = field(default_factory=set)  # nodes killed for good: their exit is no failure
    _pending: list[FaultSpec] = field(default_factory=list)
    _resume: list[tuple[float, str, int]] = field(default_factory=list)  # (when, node, pid) to SIGCONT
    _start: float | None = None

    def __post_init__(self) -> None:
        self._pending = sorted(self.specs, key=lambda s: s.t0)

    def started(self) -> None:
        """The plant was told to start: T counts from its sim time 0, a moment later."""
        self._start = time.monotonic() + START_LEAD_S

    def tick(self, procs: dict[str, subprocess.Popen], respawn: Callable[[str, float], subprocess.Popen]) -> None:
        """Do what is due; ``respawn(node, remaining_s)`` starts a fresh node process."""
        if self._start is None:
            return
        now = time.monotonic() - self._start
        for when, node, pid in list(self._resume):
            if now >= when:
                self._resume.remove((when, node, pid))
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGCONT)
        while self._pending and now >= self._pending[0].t0:
            spec = self._pending.pop(0)
            node, proc = spec.target, procs.get(spec.target)
            if proc is None or proc.poll() is not None:
                self.done.append({"fault": spec.text, "at_s": now, "done": False, "why": f"the {node} had exited"})
                continue
            if spec.kind == "stop":
                os.kill(proc.pid, signal.SIGSTOP)
                self._resume.append((now + spec.duration_ms * 1e-3, node, proc.pid))
            else:
                proc.kill()
                proc.wait()
                if spec.kind == "kill":
                    self.dead.add(node)
                else:
                    procs[node] = respawn(node, max(0.0, spec.t0))
            self.done.append({"fault": spec.text, "at_s": now, "done": True})

    def resume_all(self) -> None:
        """Before the run is stopped: no node stays frozen."""
        for _, _, pid in self._resume:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        self._resume.clear()
