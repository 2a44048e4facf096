"""The flusher thread of :class:`~hil.telemetry.telemetry.Telemetry`: Rerun logging off the loop thread.

A daemon thread wakes every ``period`` seconds, drains the groups' deques, converts each group's
rows to numpy (in slices, releasing the GIL between entities) and sends one
``RecordingStream.send_columns`` per entity, with two timelines: ``sim_time`` (a
``timedelta64[ns]`` duration, exact to the nanosecond) and ``wall_time`` (a ``datetime64[ns]``
timestamp, estimated at the drain or read per row with ``group(..., wall_clock=True)``). Each
sink has its own ``RecordingStream`` (same application and recording id), so a slow viewer cannot
hold back a file. After every batch the thread flushes each stream with a timeout; a stream whose
flush times out is marked unhealthy and the following batches for it are dropped (and counted)
until a flush succeeds again, so neither this process nor Rerun's own queue grows without bound
when a viewer is slow or hung. A ``connect`` sink whose server is not listening is only probed
(about once a second) and connected when it answers.

Paced loops (:meth:`Telemetry.pace_with`): each piece of the flusher's work (a slice's conversion,
one entity's column and send, about 0.2 ms each) first waits until the loop sleeps with room for
it, so the flusher holds the GIL while the loop sleeps, not while it computes.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from operator import itemgetter
from pathlib import Path

import numpy as np

from ..lazy import lazy_import
from ..timing import IdleWindow, background_threads_idle
from .blueprint import SIM_TIMELINE, STATE, WALL_TIMELINE, entity, series_style
from .groups import Group
from .viewer import url_is_listening

rr = lazy_import("rerun")  # imported when telemetry is first used, not with this module

_time_ns = time.time_ns

_RETRY_FLUSH_TIMEOUT_S = 0.05
# Rows converted and sent at a time. Paced (real time), small pieces that fit the loop's idle
# windows; otherwise (lockstep, simulate) large ones: each Rerun call costs about 0.1 ms whatever
# its size, and with both cores busy every call that holds the GIL can be preempted while the
# loop thread waits for it, so fewer calls cost the loop less.
_SLICE_ROWS_PACED = 512
_SLICE_ROWS = 8192
# With a paced loop (IdleWindow): the most idle time a piece of flusher work asks for (the plant's
# window at 800 Hz is about 0.6 ms), and how long it waits for one before it goes on anyway.
_IDLE_NEED_MAX_S = 0.4e-3
_IDLE_TIMEOUT_S = 0.5
_SIM_NS, _VALUES, _WALL_NS = itemgetter(0), itemgetter(1), itemgetter(2)


@dataclass
class _Stream:
    label: str
    kind: str  # "grpc" | "file"
    rec: rr.RecordingStream | None  # None: a gRPC sink whose server was not listening yet
    healthy: bool = True
    sent_rows: int = 0
    dropped_rows: int = 0
    last_error: str | None = None
    path: Path | None = None
    url: str | None = None
    connect: Callable[[], rr.RecordingStream] | None = None
    next_probe: float = 0.0


@dataclass
class _Columns:
    index: list
    entities: tuple[str, ...]
    by_signal: np.ndarray  # one row of values per entity
    rows: int

    def column(self, j: int):
        """The Rerun column of entity ``j``, built when it is sent (about 0.1 ms each)."""
        return rr.Scalars.columns(scalars=self.by_signal[j])


class _Flusher:
    """What the flusher thread does; the base of :class:`~hil.telemetry.telemetry.Telemetry`.

    ``Telemetry.__init__`` sets the state declared here and starts :meth:`_run` in a thread.
    """

    node: str
    period: float
    flush_timeout: float
    close_timeout: float
    _notify: Callable[[str], None]
    _streams: list[_Stream]
    _groups: list[Group]
    _groups_lock: threading.Lock
    _states: deque
    _state_expected: int
    dropped_states: int
    _stop: threading.Event
    cycles: int
    max_cycle_s: float
    errors: list[str]
    _idle: IdleWindow | None
    _work_cost: float
    idle_waits: int
    idle_timeouts: int

    def _when_idle(self) -> float:
        """Wait for the loop to be idle, if it is paced; returns the clock time the work starts."""
        idle = self._idle
        if idle is not None and not self._stop.is_set():
            self.idle_waits += 1
            if not idle.wait(min(1.5 * self._work_cost, _IDLE_NEED_MAX_S), _IDLE_TIMEOUT_S):
                self.idle_timeouts += 1
        return time.perf_counter()

    def _worked(self, started: float) -> None:
        self._work_cost += 0.2 * ((time.perf_counter() - started) - self._work_cost)

    def _run(self) -> None:
        try:
            while not self._stop.wait(self.period):
                self._cycle(self.flush_timeout)
            self._cycle(None)
        except BaseException as exc:  # never let the flusher die silently
            self._error(f"telemetry flusher of {self.node!r} failed: {exc!r}")
        finally:
            with self._groups_lock:
                for g in self._groups:
                    g._close()
            self._shutdown_streams()

    def _error(self, msg: str) -> None:
        if len(self.errors) < 20:
            self.errors.append(msg)
        if len(self.errors) <= 3:
            self._notify(msg)

    def _cycle(self, flush_timeout: float | None) -> None:
        """One flush: drain, convert, send, check each stream. ``None`` is the final flush."""
        started = time.perf_counter()
        if self._idle is not None:  # threads Rerun started since the last cycle: out of the loop's way too
            background_threads_idle(self._idle.loop_tid)
        with self._groups_lock:
            groups = list(self._groups)
        batches = [(g, rows) for g in groups if (rows := g._drain())]
        states = self._drain_states()
        wall_now = _time_ns()
        live = [s for s in self._streams if s.healthy and s.rec is not None]
        n_rows = sum(len(rows) for _, rows in batches)
        for s in self._streams:
            if not (s.healthy and s.rec is not None):
                s.dropped_rows += n_rows
        if live:
            for g, rows in batches:
                try:
                    self._send_batch(g, rows, live, wall_now)
                except Exception as exc:
                    self._error(f"telemetry: cannot send rows of {g.entities[0]}...: {exc!r}")
            if states:
                self._send_states(states, live)
        sent = bool(batches or states)
        for s in self._streams:
            self._check(s, flush_timeout, sent)
        self.cycles += 1
        self.max_cycle_s = max(self.max_cycle_s, time.perf_counter() - started)

    def _check(self, s: _Stream, flush_timeout: float | None, sent: bool = True) -> None:
        if s.rec is None:
            if flush_timeout is not None:
                self._try_connect(s)
            return
        if not sent and s.healthy and flush_timeout is not None:
            return  # nothing new since the last flush, which succeeded: no Rerun call at all
        if flush_timeout is None:  # final flush
            timeout = 60.0 if s.kind == "file" else self.close_timeout
            if not s.healthy:
                timeout = min(timeout, 0.5)
        else:
            timeout = flush_timeout if s.healthy else _RETRY_FLUSH_TIMEOUT_S
        try:
            s.rec.flush(timeout_sec=timeout)
        except Exception as exc:
            s.last_error = str(exc)
            if s.healthy:
                s.healthy = False
                self._notify(f"telemetry: sink {s.label} is not keeping up ({exc}); "
                             "dropping its telemetry until it catches up")
            return
        if not s.healthy:
            s.healthy = True
            self._notify(f"telemetry: sink {s.label} caught up again")

    def _drain_states(self) -> list[tuple]:
        dq = self._states
        n = len(dq)
        if not n:
            return []
        rows = [dq.popleft() for _ in range(n)]
        last = rows[-1][0]
        self.dropped_states += (last - self._state_expected + 1) - n
        self._state_expected = last + 1
        return rows

    def _send_batch(self, g: Group, rows: list[tuple], live: list[_Stream], wall_now: int) -> None:
        n = len(rows)
        try:
            t_ns = np.fromiter(map(_SIM_NS, rows), np.int64, n)
        except (TypeError, ValueError):
            t_ns = np.array([int(r[0]) for r in rows], dtype=np.int64)
        if g.wall_clock:
            w_ns = np.fromiter(map(_WALL_NS, rows), np.int64, n)
        else:
            # estimate for loops paced to real time: wall = sim time + offset, the offset being the
            # smallest lag seen between the newest row's sim time and the drain; never after now
            g._offset = min(g._offset, wall_now - int(t_ns[-1]))
            w_ns = np.minimum(t_ns + g._offset, wall_now)
        w_ns = np.maximum.accumulate(np.maximum(w_ns, g._last_wall))
        g._last_wall = int(w_ns[-1])
        step = _SLICE_ROWS_PACED if self._idle is not None else _SLICE_ROWS
        for lo in range(0, n, step):
            hi = min(n, lo + step)
            started = self._when_idle()
            cols = self._convert(g, rows[lo:hi], t_ns[lo:hi], w_ns[lo:hi])
            self._worked(started)
            if cols is None:
                continue
            for j, path in enumerate(cols.entities):
                # one entity at a time, column built and sent in one piece of about 0.2 ms
                started = self._when_idle()
                column = cols.column(j)
                for s in live:
                    s.rec.send_columns(path, indexes=cols.index, columns=column)
                self._worked(started)
                time.sleep(0)  # release the GIL: a real-time thread waiting for it gets it now
            for s in live:
                s.sent_rows += cols.rows

    def _convert(self, g: Group, rows: list[tuple], t_ns: np.ndarray, w_ns: np.ndarray) -> _Columns | None:
        k = len(g.entities)
        n = len(rows)
        values = list(map(_VALUES, rows))
        vals = None
        try:
            if set(map(len, values)) == {k}:
                vals = np.fromiter(itertools.chain.from_iterable(values), np.float64, n * k).reshape(n, k)
        except (TypeError, ValueError):
            vals = None
        if vals is None:  # slow path: some rows are malformed
            ok = np.fromiter((_row_ok(v, k) for v in values), bool, n)
            g.bad_rows += int(n - ok.sum())
            if not ok.any():
                return None
            vals = np.array([v for v, good in zip(values, ok, strict=True) if good], dtype=np.float64).reshape(-1, k)
            t_ns, w_ns, n = t_ns[ok], w_ns[ok], int(ok.sum())
        index = [rr.TimeColumn(SIM_TIMELINE, duration=t_ns.view("timedelta64[ns]")),
                 rr.TimeColumn(WALL_TIMELINE, timestamp=w_ns.view("datetime64[ns]"))]
        return _Columns(index, g.entities, np.ascontiguousarray(vals.T), n)

    def _try_connect(self, s: _Stream) -> None:
        """A gRPC sink whose server was not there: probe it about once a second, connect when it is.

        (A ``GrpcSink`` to a port where nothing listens queues everything and makes the process
        wait about 10 s at exit, so it is only created once the server answers.)
        """
        now = time.monotonic()
        if now < s.next_probe or s.url is None or s.connect is None:
            return
        s.next_probe = now + 1.0
        if not url_is_listening(s.url):
            return
        s.rec = s.connect()
        s.healthy = True
        s.last_error = None
        with self._groups_lock:
            groups = [g for g in self._groups if g._styled]
        for g in groups:
            self._send_styles(g, [s])
        self._notify(f"telemetry: {s.label} is listening now; sending from here on")

    def _send_styles(self, g: Group, streams: Sequence[_Stream] | None = None) -> None:
        for path in g.entities:
            name, colour = series_style(path)
            style = rr.SeriesLines(names=[name], colors=[colour]) if colour else rr.SeriesLines(names=[name])
            for s in streams if streams is not None else self._streams:
                if s.rec is not None:
                    s.rec.log(path, style, static=True)

    def _send_states(self, states: list[tuple], live: list[_Stream]) -> None:
        by_node: dict[str, list[tuple]] = {}
        for row in states:
            by_node.setdefault(row[3], []).append(row)
        for node, rows in by_node.items():
            t_ns = np.array([r[1] for r in rows], dtype=np.int64)
            w_ns = np.array([r[2] for r in rows], dtype=np.int64)
            index = [rr.TimeColumn(SIM_TIMELINE, duration=t_ns.view("timedelta64[ns]")),
                     rr.TimeColumn(WALL_TIMELINE, timestamp=w_ns.view("datetime64[ns]"))]
            columns = rr.TextLog.columns(text=[r[4] for r in rows], level=[r[5] for r in rows])
            for s in live:
                s.rec.send_columns(entity(node, STATE), indexes=index, columns=columns)

    def _shutdown_streams(self) -> None:
        # files first: a gRPC sink whose server is gone can take seconds to give up
        for s in sorted(self._streams, key=lambda s: s.kind != "file"):
            if s.rec is None:
                continue
            try:
                s.rec.disconnect()
            except Exception as exc:
                self._error(f"telemetry: closing {s.label} failed: {exc!r}")


def _row_ok(values: object, k: int) -> bool:
    try:
        return len(values) == k and all(  # type: ignore[arg-type]
            isinstance(x, (int, float, np.floating, np.integer)) for x in values)  # type: ignore[attr-defined]
    except TypeError:
        return False


_warmed_up = False


def _warm_up() -> None:
    """Pay pyarrow's and rerun's first-call costs (~20 ms) now, not in the flusher mid-run."""
    global _warmed_up
    if _warmed_up:
        return
    t = np.zeros(1, dtype=np.int64)
    rr.TimeColumn(SIM_TIMELINE, duration=t.view("timedelta64[ns]"))
    rr.TimeColumn(WALL_TIMELINE, timestamp=t.view("datetime64[ns]"))
    rr.Scalars.columns(scalars=np.zeros(1))
    rr.TextLog.columns(text=["x"], level=["INFO"])
    rr.SeriesLines(names=["x"], colors=[(0, 0, 0)])
    _warmed_up = True
