"""The hot path of telemetry: what the real-time loops call every step.

A node asks its :class:`~hil.telemetry.telemetry.Telemetry` for a :class:`Group` of signals once,
before its loop, and then calls ``grp.append(sim_time_ns, values)`` every step. ``append`` does one
``deque.append`` of ``(sim_time_ns, values)``: no Rerun call, no lock, no clock read, so the loop
never waits on Rerun. The flusher thread (:mod:`hil.telemetry.flusher`) takes the rows out.

:class:`NullTelemetry` and :class:`NullGroup` have the same API and do nothing (``--rerun off``).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

from ..timing import IdleWindow
from .blueprint import APP_ID, entity

_time_ns = time.time_ns


# =============================================================================================
# Null implementation (sink 'off')
# =============================================================================================


class NullGroup:
    """Same API as :class:`Group`; does nothing."""

    __slots__ = ("node", "signals", "entities")

    def __init__(self, node: str, signals: Sequence[str]) -> None:
        self.node = node
        self.signals = tuple(signals)
        self.entities = tuple(entity(node, s) for s in self.signals)

    def append(self, sim_time_ns: int, values: Sequence[float]) -> None:
        pass


class NullTelemetry:
    """Same API as :class:`~hil.telemetry.telemetry.Telemetry`; logs nothing (``--rerun off``)."""

    enabled = False
    groups: tuple = ()
    recording_id: str | None = None
    app_id = APP_ID

    def group(self, node: str, signals: Sequence[str], *, wall_clock: bool = False) -> NullGroup:
        return NullGroup(node, signals)

    def state(self, node: str, sim_time_ns: int, text: str, level: str = "INFO") -> None:
        pass

    def pace_with(self, window: IdleWindow) -> None:
        pass

    def stats(self) -> dict[str, Any]:
        return {"rows_appended": 0, "rows_dropped": 0, "rows_bad": 0, "rows_buffered": 0,
                "buffer_overflows": 0, "sinks": {}}

    def close(self, timeout: float | None = None) -> None:
        pass

    def __enter__(self) -> NullTelemetry:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# =============================================================================================
# Group: the hot path
# =============================================================================================


class Group:
    """A fixed set of scalar signals of one node, appended together at one sim time.

    ``append`` is the whole hot path: one ``deque.append`` of ``(sim_time_ns, values)``. The
    flusher thread takes the rows out with ``popleft`` (no lock: both ends of a deque are
    thread-safe) and keeps at most ``max_rows`` of them per drain, dropping and counting the
    oldest. A hard bound of ``4 * max_rows`` on the deque itself keeps memory finite even if the
    flusher were stalled; rows lost to it are not counted individually (``buffer_overflows``
    says it happened).

    ``wall_time`` of each row is estimated by the flusher as its sim time plus the smallest
    wall-minus-sim offset seen at a drain (kept monotonic and never later than the drain), which
    is close for loops paced to real time and only indicative for faster-than-real-time runs.
    With ``wall_clock=True`` each append also reads ``time.time_ns()`` (about 0.1 to 1 µs more).
    """

    __slots__ = ("node", "signals", "entities", "wall_clock", "_dq", "_push", "_max_rows", "_styled",
                 "_taken", "_last_wall", "_offset", "dropped_rows", "bad_rows", "buffer_overflows")

    def __init__(self, node: str, signals: Sequence[str], max_rows: int, wall_clock: bool = False) -> None:
        self.node = node
        self.signals = tuple(signals)
        self.entities = tuple(entity(node, s) for s in self.signals)
        self.wall_clock = wall_clock
        self._max_rows = max_rows
        self._dq: deque = deque(maxlen=4 * max_rows)
        self._push = self._dq.append
        self._styled = False
        self._taken = 0  # rows the flusher took out of the deque
        self._last_wall = 0
        self._offset = 2**62
        self.dropped_rows = 0  # dropped because more than max_rows waited
        self.bad_rows = 0  # rows whose values did not have one float per signal
        self.buffer_overflows = 0  # drains that found the hard bound reached

    def append(self, sim_time_ns: int, values: Sequence[float]) -> None:
        """Buffer one row: ``values[i]`` is the value of ``signals[i]`` at ``sim_time_ns`` (an int)."""
        self._push((sim_time_ns, values))

    # -- flusher side ---------------------------------------------------------------------
    def _drain(self) -> list[tuple]:
        dq = self._dq
        n = len(dq)
        if not n:
            return []
        if n >= dq.maxlen:  # type: ignore[operator]
            self.buffer_overflows += 1
        pop = dq.popleft
        rows = [pop() for _ in range(n)]
        self._taken += n
        if n > self._max_rows:
            self.dropped_rows += n - self._max_rows
            del rows[: n - self._max_rows]
        return rows

    def _appended(self) -> int:
        return self._taken + len(self._dq)

    def keep_only(self, keep: Callable[[int], bool]) -> None:
        """From now on buffer only the rows whose sim time (ns) ``keep`` accepts: for a measurement
        tool that sets a loop with telemetry against the same loop without (see hil.nodes.observer)."""
        push = self._push

        def gated(row: tuple) -> None:
            if keep(row[0]):
                push(row)

        self._push = gated

    def _close(self) -> None:
        self._push = _discard


class _WallClockGroup(Group):
    __slots__ = ()

    def append(self, sim_time_ns: int, values: Sequence[float]) -> None:
        self._push((sim_time_ns, values, _time_ns()))


def _discard(row: object) -> None:
    pass
