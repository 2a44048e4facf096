"""Telemetry recorder: a cheap hot path for the real-time loops, Rerun logging off the loop thread.

Hot path
--------
A node asks its :class:`Telemetry` for a :class:`Group` of signals once, before its loop, and
then calls ``grp.append(sim_time_ns, values)`` every step. ``append`` does one ``deque.append`` of
``(sim_time_ns, values)``: no Rerun call, no lock, no clock read. The flusher takes rows out with
``popleft`` and keeps at most ``max_buffered_rows`` per group and drain, dropping (and counting)
the oldest; a hard bound of four times that on the deque keeps memory finite even if the flusher
were stalled.

A daemon thread wakes every ``period`` seconds (0.5 s by default), drains the deques, converts
each group's rows to numpy (in slices, releasing the GIL between entities) and sends one
``RecordingStream.send_columns`` per entity, with two timelines: ``sim_time`` (a
``timedelta64[ns]`` duration, exact to the nanosecond) and ``wall_time`` (a ``datetime64[ns]``
timestamp, estimated at the drain or read per row with ``group(..., wall_clock=True)``). Each
sink has its own ``RecordingStream`` (same application and recording id), so a slow viewer cannot
hold back a file. After every batch the thread flushes each stream with a timeout; a stream whose
flush times out is marked unhealthy and the following batches for it are dropped (and counted)
until a flush succeeds again, so neither this process nor Rerun's own queue grows without bound
when a viewer is slow or hung. A ``connect`` sink whose server is not listening is only probed
(about once a second) and connected when it answers. The loop thread never waits on Rerun.

Paced loops (:meth:`Telemetry.pace_with`): each piece of the flusher's work (a slice's conversion,
one entity's column and send, about 0.2 ms each) first waits until the loop sleeps with room for
it, so the flusher holds the GIL while the loop sleeps, not while it computes.

One recording from several processes
------------------------------------
Every process logs with application id ``ehs_hil`` and the same recording id; Rerun merges
streams that share both into one recording. ``hil demo`` creates a :class:`TelemetrySession`,
which picks the recording id, starts what has to live in the parent and gives each child the
command-line arguments (:meth:`TelemetrySession.child_args`) that make it join:

``spawn``
    the parent starts the native viewer (``rerun --port 9876 --bind 127.0.0.1``, detached; an
    already running viewer on that port is reused) and the children get ``connect=`` to it.
``connect=URL``
    the children get the same ``connect=URL``.
``serve``
    the parent starts ``rerun --serve-web --bind 127.0.0.1 --port G --web-viewer-port W`` in a
    process group of its own and prints the browser URL; the children get ``connect=`` to its
    gRPC port. (``rr.serve_web_viewer`` of rerun-sdk 0.41 binds 0.0.0.0, hence the CLI with
    ``--bind``.) The server buffers the run for browsers that connect late and is stopped, as a
    process group, by :meth:`TelemetrySession.finish`.
``save=PATH.rrd``
    two processes cannot append to one file. The parent creates a part directory next to PATH;
    each child writes its own part file there (``part=DIR``), the parent writes a part holding
    the default blueprint and the recording name, and :meth:`TelemetrySession.finish` merges all
    parts into PATH with ``rerun rrd merge`` (the CLI bundled with rerun-sdk; if it is missing or
    fails, the parts are re-logged into PATH through ``RrdReader`` and ``send_chunks``). The
    result holds one recording store (one recording id, both nodes) and one blueprint store.

In every case the blueprint is sent once, by the parent; the children get
``--rerun-no-blueprint``.

A single process (``hil simulate``, or one node run by hand) uses :func:`open_telemetry`
directly; ``spawn`` and ``serve`` then start their helper process themselves, and ``save`` writes
the file directly.
"""

from __future__ import annotations

import atexit
import itertools
import os
import shutil
import subprocess
import sys
import threading
import time
import uuid
import warnings
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime
from operator import itemgetter
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import HilError
from ..lazy import lazy_import
from ..timing import IdleWindow, background_threads_idle
from .ab import ABWindows
from .blueprint import APP_ID, SIM_TIMELINE, STATE, WALL_TIMELINE, default_blueprint, entity, series_style
from .sinks import (
    DEFAULT_GRPC_PORT,
    HelperProcess,
    SinkSpec,
    default_sink_specs,
    find_rerun_binary,
    parse_sink_specs,
    serve_argv,
    start_server,
    start_viewer,
    telemetry_options,
    url_is_listening,
    viewer_argv,
)

rr = lazy_import("rerun")  # imported when telemetry is first used, not with this module

Notify = Callable[[str], None]

_time_ns = time.time_ns

# Each Rerun call and each chunk it writes costs about the same whatever its size, so the flush
# period sets most of the telemetry's CPU. Measured in 20 s real-time runs: the plant process's
# CPU rose by 0.9 to 1.1 s with a 0.15 s period and by 0.4 s or less with 0.6 s, and on this host
# the CPU a VM uses is what brings its stalls. Half a second is still live to a person watching.
DEFAULT_PERIOD_S = 0.5
DEFAULT_MAX_BUFFERED_ROWS = 100_000
DEFAULT_FLUSH_TIMEOUT_S = 1.0
DEFAULT_CLOSE_TIMEOUT_S = 5.0
_RETRY_FLUSH_TIMEOUT_S = 0.05
_MAX_BUFFERED_STATES = 10_000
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


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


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
    """Same API as :class:`Telemetry`; logs nothing (``--rerun off``)."""

    enabled = False
    ab: ABWindows | None = None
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

    def _close(self) -> None:
        self._push = _discard


class _WallClockGroup(Group):
    __slots__ = ()

    def append(self, sim_time_ns: int, values: Sequence[float]) -> None:
        self._push((sim_time_ns, values, _time_ns()))


class _AlternatingGroup(Group):
    """A group that appends only in the even windows of ``--rerun-ab`` (see :mod:`hil.telemetry.ab`)."""

    __slots__ = ("_ab_period_ns",)

    def __init__(self, node: str, signals: Sequence[str], max_rows: int, wall_clock: bool,
                 windows: ABWindows) -> None:
        super().__init__(node, signals, max_rows, wall_clock)
        self._ab_period_ns = windows.period_ns

    def append(self, sim_time_ns: int, values: Sequence[float]) -> None:
        if not (sim_time_ns // self._ab_period_ns) & 1:
            self._push((sim_time_ns, values, _time_ns()) if self.wall_clock else (sim_time_ns, values))


def _discard(row: object) -> None:
    pass


# =============================================================================================
# Telemetry
# =============================================================================================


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


class Telemetry:
    """Logs groups of scalars and node states to one or more Rerun sinks, off the caller's thread.

    Create it with :func:`open_telemetry` or :meth:`TelemetrySession.open`. The loops call
    :meth:`group` once and then only ``Group.append``; :meth:`state` for state changes.
    """

    enabled = True

    def __init__(self, node: str, streams: list[_Stream], *, recording_id: str, app_id: str = APP_ID,
                 period: float = DEFAULT_PERIOD_S, max_buffered_rows: int = DEFAULT_MAX_BUFFERED_ROWS,
                 flush_timeout: float = DEFAULT_FLUSH_TIMEOUT_S,
                 close_timeout: float = DEFAULT_CLOSE_TIMEOUT_S, notify: Notify | None = None,
                 ab_period_s: float | None = None) -> None:
        if period <= 0:
            raise ValueError("period must be positive")
        # --rerun-ab: log only in alternate windows of sim time, to measure what telemetry costs
        self.ab = ABWindows.for_flush_period(ab_period_s, period) if ab_period_s is not None else None
        if max_buffered_rows < 1:
            raise ValueError("max_buffered_rows must be at least 1")
        self.node = node
        self.recording_id = recording_id
        self.app_id = app_id
        self.period = period
        self.max_buffered_rows = max_buffered_rows
        self.flush_timeout = flush_timeout
        self.close_timeout = close_timeout
        self._notify = notify or _stderr
        self._streams = streams
        self._groups: list[Group] = []
        self._entities: set[str] = set()
        self._groups_lock = threading.Lock()
        self._states: deque = deque(maxlen=_MAX_BUFFERED_STATES)
        self._push_state = self._states.append
        self._state_next = itertools.count().__next__
        self._state_expected = 0
        self.dropped_states = 0
        self._stop = threading.Event()
        self._closed = False
        self._on_close: list[Callable[[], object]] = []
        self.session: TelemetrySession | None = None  # set when this object owns a viewer/server
        self.cycles = 0
        self.max_cycle_s = 0.0
        self.errors: list[str] = []
        self._idle: IdleWindow | None = None
        self._work_cost = 100e-6  # running estimate of one piece of flusher work (convert, send)
        self.idle_waits = 0  # pieces of work that waited for the loop to be idle
        self.idle_timeouts = 0  # ... and went on without (the loop did not sleep for _IDLE_TIMEOUT_S)
        _warm_up()
        self._thread = threading.Thread(target=self._run, name=f"hil-telemetry-{node}", daemon=True)
        self._thread.start()
        atexit.register(self.close)

    # -- API used by the nodes ------------------------------------------------------------
    def group(self, node: str, signals: Sequence[str], *, wall_clock: bool = False) -> Group:
        """A group of scalar signals logged at ``/<node>/<signal>``. Call before the loop starts.

        ``wall_clock=True`` stamps each row with ``time.time_ns()`` at append (see :class:`Group`).
        """
        if self._closed:
            raise HilError("telemetry is closed")
        signals = tuple(signals)
        if not signals:
            raise HilError("a telemetry group needs at least one signal")
        if self.ab is not None:
            grp: Group = _AlternatingGroup(node, signals, self.max_buffered_rows, wall_clock, self.ab)
        else:
            grp = (_WallClockGroup if wall_clock else Group)(node, signals, self.max_buffered_rows, wall_clock)
        with self._groups_lock:
            clash = self._entities.intersection(grp.entities)
            if clash or len(set(grp.entities)) != len(grp.entities):
                raise HilError(f"telemetry entity logged by two groups: {', '.join(sorted(clash)) or signals}")
            self._entities.update(grp.entities)
        # series names and colours (static), here in the caller's setup rather than in the flusher
        self._send_styles(grp)
        grp._styled = True
        with self._groups_lock:
            self._groups.append(grp)
        return grp

    def state(self, node: str, sim_time_ns: int, text: str, level: str = "INFO") -> None:
        """Log the node's state as text at ``/<node>/state`` (cheap; sent by the flusher)."""
        self._push_state((self._state_next(), sim_time_ns, _time_ns(), node, str(text), level))

    def pace_with(self, window: IdleWindow) -> None:
        """Do the flusher's work only while the caller's paced loop sleeps (see :class:`IdleWindow`).

        Each conversion and each send waits for an open window with room for it (its expected
        duration, from the pieces before); the final flush at close does not wait.
        """
        self._idle = window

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

    def stats(self) -> dict[str, Any]:
        with self._groups_lock:
            groups = list(self._groups)
        return {
            "rows_appended": sum(g._appended() for g in groups),
            "rows_dropped": sum(g.dropped_rows for g in groups),
            "rows_bad": sum(g.bad_rows for g in groups),
            "rows_buffered": sum(len(g._dq) for g in groups),
            "buffer_overflows": sum(g.buffer_overflows for g in groups),
            "states_dropped": self.dropped_states,
            "cycles": self.cycles,
            "max_cycle_s": self.max_cycle_s,
            "idle_waits": self.idle_waits,
            "idle_timeouts": self.idle_timeouts,
            "errors": list(self.errors),
            "sinks": {s.label: {"healthy": s.healthy, "sent_rows": s.sent_rows,
                                "dropped_rows": s.dropped_rows, "last_error": s.last_error}
                      for s in self._streams},
        }

    @property
    def sinks(self) -> list[str]:
        return [s.label for s in self._streams]

    def close(self, timeout: float | None = None) -> None:
        """Send what is buffered, flush and close every sink. Idempotent.

        Waits at most about ``timeout`` seconds (default: enough for the flush and disconnect
        timeouts); a sink that is still busy then is left to finish in the background.
        """
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        self._stop.set()
        if timeout is None:
            timeout = 2 * self.close_timeout + 60.0 * any(s.kind == "file" for s in self._streams) + 2.0
        self._thread.join(timeout)
        if self._thread.is_alive():
            self._notify(f"telemetry: sinks of {self.node!r} still busy after {timeout:.0f} s; not waiting")
        st = self.stats()
        dropped = st["rows_dropped"] + st["buffer_overflows"] + sum(s.dropped_rows for s in self._streams)
        if dropped or st["rows_bad"]:
            parts = [f"{s.label}: {s.dropped_rows} rows" for s in self._streams if s.dropped_rows]
            if st["rows_dropped"]:
                parts.append(f"buffer full: {st['rows_dropped']} rows")
            if st["buffer_overflows"]:
                parts.append("and more not counted: the flusher fell far behind")
            if st["rows_bad"]:
                parts.append(f"malformed: {st['rows_bad']} rows")
            self._notify(f"telemetry: {self.node!r} dropped telemetry ({'; '.join(parts)})")
        for callback in self._on_close:
            callback()

    def __enter__(self) -> Telemetry:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- flusher thread ---------------------------------------------------------------------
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


# =============================================================================================
# opening
# =============================================================================================


def _new_stream(app_id: str, recording_id: str) -> rr.RecordingStream:
    # The flusher sends whole chunks and flushes after each batch, so Rerun's own batcher need
    # not wake up often (its default tick is a few ms: a hundred wake-ups a second per stream).
    return rr.RecordingStream(app_id, recording_id=recording_id, make_default=False,
                              make_thread_default=False, default_enabled=True,
                              batcher_config=rr.ChunkBatcherConfig(flush_tick=1.0))


_part_counter = itertools.count(1)


def _grpc_stream(app_id: str, recording_id: str, url: str, blueprint: Any) -> rr.RecordingStream:
    rec = _new_stream(app_id, recording_id)
    rec.set_sinks(rr.GrpcSink(url), default_blueprint=blueprint)
    if blueprint is not None:
        rec.send_recording_name(_recording_name())
    return rec


def _make_streams(node: str, specs: Sequence[SinkSpec], recording_id: str, app_id: str,
                  send_blueprint: bool, notify: Notify) -> list[_Stream]:
    blueprint = default_blueprint() if send_blueprint else None
    streams: list[_Stream] = []
    try:
        for spec in specs:
            if spec.kind == "connect":
                assert spec.url is not None
                label = f"connect={spec.url}"

                def connect(url: str = spec.url) -> rr.RecordingStream:
                    return _grpc_stream(app_id, recording_id, url, blueprint)

                if url_is_listening(spec.url):
                    streams.append(_Stream(label, "grpc", connect(), url=spec.url, connect=connect))
                else:
                    notify(f"telemetry: nothing listens at {spec.url} (start a viewer with: rerun); "
                           "its telemetry is dropped until one does")
                    streams.append(_Stream(label, "grpc", None, healthy=False, url=spec.url, connect=connect,
                                           last_error=f"nothing listens at {spec.url}",
                                           next_probe=time.monotonic() + 1.0))
                continue
            rec = _new_stream(app_id, recording_id)
            if spec.kind == "save":
                assert spec.path is not None
                rec.set_sinks(rr.FileSink(spec.path), default_blueprint=blueprint)
                streams.append(_Stream(f"save={spec.path}", "file", rec, path=spec.path))
            elif spec.kind == "part":
                assert spec.path is not None
                safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in node) or "node"
                path = spec.path / f"{safe}-{os.getpid()}-{next(_part_counter)}.rrd"
                rec.set_sinks(rr.FileSink(path))
                streams.append(_Stream(f"part={path}", "file", rec, path=path))
            else:
                raise HilError(f"internal: sink {spec} must be resolved by a TelemetrySession")
    except Exception:
        for s in streams:
            if s.rec is not None:
                s.rec.disconnect()
        raise
    return streams


def open_telemetry(node: str, specs: Iterable[str | SinkSpec] | None, recording_id: str | None = None,
                   app_id: str = APP_ID, *, send_blueprint: bool = True, notify: Notify | None = None,
                   **options: Any) -> Telemetry | NullTelemetry:
    """Telemetry for one process.

    ``specs`` are ``--rerun`` values (strings or :class:`SinkSpec`); empty means the default rule.
    A child of ``hil demo`` gets them, and ``recording_id``/``app_id``, from
    :meth:`TelemetrySession.child_args` (see :func:`telemetry_from_args`). ``spawn`` and ``serve``
    start their helper process here, owned by the returned object and handled by its ``close``.
    ``options`` go to :class:`Telemetry` (``period``, ``max_buffered_rows``, ``flush_timeout``,
    ``close_timeout``).
    """
    notify = notify or _stderr
    parsed = _resolve(specs, notify)
    if all(s.kind == "off" for s in parsed):
        _no_ab_without_sink(options.get("ab_period_s"))
        return NullTelemetry()
    if any(s.kind in ("spawn", "serve") for s in parsed):
        session = TelemetrySession(parsed, recording_id, app_id, notify=notify,
                                   ab_period_s=options.pop("ab_period_s", None))
        try:
            tel = session.open(node, **options)
        except BaseException:
            session.finish()
            raise
        if isinstance(tel, Telemetry):
            tel.session = session
            tel._on_close.append(session.finish)
        return tel
    recording_id = recording_id or str(uuid.uuid4())
    streams = _make_streams(node, parsed, recording_id, app_id, send_blueprint, notify)
    if send_blueprint:
        for s in streams:
            if s.kind == "file" and s.rec is not None:
                s.rec.send_recording_name(_recording_name())
    tel = Telemetry(node, streams, recording_id=recording_id, app_id=app_id, notify=notify, **options)
    saved = [s.path for s in streams if s.label.startswith("save=")]
    if saved:
        def tell() -> None:
            for p in saved:
                notify(f"telemetry saved to {p}; open it with: rerun {p}")

        tel._on_close.append(tell)
    return tel


def _resolve(specs: Iterable[str | SinkSpec] | None, notify: Notify) -> list[SinkSpec]:
    parsed = parse_sink_specs(specs)
    if parsed:
        return parsed
    parsed = default_sink_specs()
    what = ("a display exists: starting the Rerun viewer" if parsed[0].kind == "spawn"
            else f"no display: saving to {parsed[0].path}")
    notify(f"telemetry: {what} (choose with --rerun spawn|connect|serve|save=PATH.rrd|off)")
    return parsed


def telemetry_from_args(node: str, args: Any, **options: Any) -> Telemetry | NullTelemetry:
    """:func:`open_telemetry` from a namespace filled by :func:`add_telemetry_arguments`."""
    opts = telemetry_options(args)
    if opts.ab_period_s is not None:
        options.setdefault("ab_period_s", opts.ab_period_s)
    return open_telemetry(node, opts.specs, opts.recording_id, opts.app_id,
                          send_blueprint=opts.send_blueprint, **options)


def _no_ab_without_sink(ab_period_s: float | None) -> None:
    if ab_period_s is not None:
        raise HilError("--rerun-ab compares the loop with and without telemetry: it needs a sink, not --rerun off")


def _recording_name() -> str:
    return f"ehs_hil {datetime.now().strftime('%Y-%m-%d %H:%M:%S')}"


# =============================================================================================
# the parent side: one recording for several processes
# =============================================================================================


@dataclass
class _ParentStream:
    label: str
    rec: rr.RecordingStream


class TelemetrySession:
    """The parent's side of one recording shared by several processes (see the module docstring).

    ``TelemetrySession.for_parent(specs)`` starts what must live in the parent (viewer, server,
    part directory), :meth:`child_args` are the arguments that make a child join, :meth:`open`
    gives in-process telemetry that joins too, :meth:`finish` closes everything (merging part
    files into the ``save=`` file, stopping servers). Use it as a context manager.
    """

    def __init__(self, specs: Iterable[str | SinkSpec] | None, recording_id: str | None = None,
                 app_id: str = APP_ID, *, notify: Notify | None = None,
                 viewer_argv: Callable[[str, int], list[str]] = viewer_argv,
                 serve_argv: Callable[..., list[str]] = serve_argv, merge_with_cli: bool = True,
                 viewer_port: int = DEFAULT_GRPC_PORT, ab_period_s: float | None = None) -> None:
        self.notify = notify or _stderr
        self.specs = _resolve(specs, self.notify)
        if ab_period_s is not None:  # checked here, before any child starts
            if all(s.kind == "off" for s in self.specs):
                _no_ab_without_sink(ab_period_s)
            ABWindows.for_flush_period(ab_period_s, DEFAULT_PERIOD_S)
        self.ab_period_s = ab_period_s
        self.recording_id = recording_id or str(uuid.uuid4())
        self.app_id = app_id
        self.viewer_argv = viewer_argv
        self.serve_argv = serve_argv
        self.merge_with_cli = merge_with_cli
        self.viewer_port = viewer_port
        self.web_url: str | None = None
        self.grpc_urls: list[str] = []
        self.save_paths: list[Path] = []
        self.part_dir: Path | None = None
        self.viewer_process: HelperProcess | None = None
        self.servers: list[HelperProcess] = []
        self._child_specs: list[SinkSpec] = []
        self._parent_streams: list[_ParentStream] = []
        self._opened: list[Telemetry] = []
        self._finished = False
        try:
            self._start()
        except BaseException:
            self._stop_helpers()
            raise

    @classmethod
    def for_parent(cls, specs: Iterable[str | SinkSpec] | None, recording_id: str | None = None,
                   app_id: str = APP_ID, **kwargs: Any) -> TelemetrySession:
        return cls(specs, recording_id, app_id, **kwargs)

    # -- setup ------------------------------------------------------------------------------
    def _start(self) -> None:
        urls: list[str] = []
        parts: list[Path] = []
        for spec in self.specs:
            if spec.kind == "spawn":
                url, proc = start_viewer(self.viewer_port, argv_factory=self.viewer_argv)
                if proc is None:
                    self.notify(f"telemetry: using the Rerun viewer already listening at {url}")
                else:
                    self.viewer_process = proc
                    self.notify(f"telemetry: started the Rerun viewer at {url} (pid {proc.pid}); "
                                "it stays open after the run")
                urls.append(url)
            elif spec.kind == "serve":
                url, web, proc = start_server(argv_factory=self.serve_argv)
                self.servers.append(proc)
                self.web_url = web
                urls.append(url)
                self.notify(f"telemetry: open {web} in a browser (gRPC at {url})")
            elif spec.kind == "connect":
                urls.append(spec.url)  # type: ignore[arg-type]
            elif spec.kind == "save":
                self.save_paths.append(spec.path)  # type: ignore[arg-type]
            elif spec.kind == "part":
                parts.append(spec.path)  # type: ignore[arg-type]
        self.grpc_urls = list(dict.fromkeys(urls))
        if self.save_paths:
            first = self.save_paths[0]
            # absolute: a child may run in another working directory
            self.part_dir = (first.parent / f".{first.stem}.parts-{self.recording_id[:8]}").resolve()
            try:
                self.part_dir.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise HilError(f"cannot create {self.part_dir}: {exc.strerror or exc}") from None
            parts.insert(0, self.part_dir)
        self._child_specs = [SinkSpec("connect", url=u) for u in self.grpc_urls]
        self._child_specs += [SinkSpec("part", path=p) for p in dict.fromkeys(parts)]
        if not self._child_specs:
            self._child_specs = [SinkSpec("off")]
            return
        # the parent's own streams carry the blueprint and the recording name
        blueprint = default_blueprint()
        targets: list[tuple[str, Any]] = []
        for u in self.grpc_urls:
            if url_is_listening(u):
                targets.append((f"connect={u}", rr.GrpcSink(u)))
            else:  # the children connect once it listens; the blueprint cannot wait for it
                self.notify(f"telemetry: nothing listens at {u} (start a viewer with: rerun); "
                            "its telemetry is dropped until one does")
        if self.part_dir is not None:
            targets.append((f"part={self.part_dir}", rr.FileSink(self.part_dir / "_session.rrd")))
        name = _recording_name()
        for label, sink in targets:
            rec = _new_stream(self.app_id, self.recording_id)
            rec.set_sinks(sink, default_blueprint=blueprint)
            rec.send_recording_name(name)
            self._parent_streams.append(_ParentStream(label, rec))

    # -- API -------------------------------------------------------------------------------
    @property
    def child_specs(self) -> list[SinkSpec]:
        return list(self._child_specs)

    def child_args(self) -> list[str]:
        """Command-line arguments that make a child process join this recording."""
        args: list[str] = []
        for spec in self._child_specs:
            args += ["--rerun", spec.to_arg()]
        args += ["--rerun-recording-id", self.recording_id, "--rerun-app-id", self.app_id,
                 "--rerun-no-blueprint"]
        if self.ab_period_s is not None:  # never with "off": refused in __init__
            args += ["--rerun-ab", repr(self.ab_period_s)]
        return args

    def open(self, node: str, **options: Any) -> Telemetry | NullTelemetry:
        """Telemetry in this process that joins the recording like a child would."""
        if self._finished:
            raise HilError("telemetry session is finished")
        if self.ab_period_s is not None:
            options.setdefault("ab_period_s", self.ab_period_s)
        tel = open_telemetry(node, self._child_specs, self.recording_id, self.app_id,
                             send_blueprint=False, notify=self.notify, **options)
        if isinstance(tel, Telemetry):
            self._opened.append(tel)
        return tel

    def hold(self, poll_s: float = 0.5) -> None:
        """While ``serve`` is active: keep serving until Ctrl-C (or the server exits)."""
        if not self.servers:
            return
        self.notify(f"telemetry: still serving {self.web_url}; press Ctrl-C to stop")
        try:
            while all(p.alive() for p in self.servers):
                time.sleep(poll_s)
        except KeyboardInterrupt:
            pass

    def finish(self, timeout: float = DEFAULT_CLOSE_TIMEOUT_S) -> list[Path]:
        """Close in-process telemetry, the parent's streams, merge part files, stop servers.

        Call it after the children have exited. Returns the ``.rrd`` files written. Idempotent.
        """
        if self._finished:
            return list(self.save_paths)
        self._finished = True
        try:
            for tel in self._opened:
                tel.close()
            for ps in self._parent_streams:
                try:
                    ps.rec.flush(timeout_sec=timeout)
                except Exception as exc:
                    self.notify(f"telemetry: {ps.label}: {exc}")
            _disconnect_all([ps.rec for ps in self._parent_streams], timeout)
            self._parent_streams.clear()
            if self.part_dir is not None:
                self._merge_parts()
        finally:
            self._stop_helpers()
        return list(self.save_paths)

    def __enter__(self) -> TelemetrySession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()

    # -- internals ---------------------------------------------------------------------------
    def _merge_parts(self) -> None:
        assert self.part_dir is not None
        parts = sorted(self.part_dir.glob("*.rrd"))
        out = self.save_paths[0]
        merge_recordings(parts, out, app_id=self.app_id, recording_id=self.recording_id,
                         use_cli=self.merge_with_cli, notify=self.notify)
        for extra in self.save_paths[1:]:
            try:
                shutil.copyfile(out, extra)
            except OSError as exc:
                raise HilError(f"cannot write {extra}: {exc.strerror or exc}") from None
        shutil.rmtree(self.part_dir, ignore_errors=True)
        for p in self.save_paths:
            self.notify(f"telemetry saved to {p}; open it with: rerun {p}")

    def _stop_helpers(self) -> None:
        for proc in self.servers:
            proc.stop()
        # the spawned native viewer is the user's window: it stays open


def _disconnect_all(recs: Sequence[rr.RecordingStream], timeout: float) -> None:
    """Disconnect streams; one whose gRPC server is gone may take seconds, so bound the wait."""
    threads = [threading.Thread(target=r.disconnect, daemon=True) for r in recs]
    for t in threads:
        t.start()
    deadline = time.monotonic() + timeout
    for t in threads:
        t.join(max(0.0, deadline - time.monotonic()))


# =============================================================================================
# merging part files
# =============================================================================================


def merge_recordings(parts: Sequence[Path], out: Path, *, app_id: str = APP_ID, recording_id: str,
                     use_cli: bool = True, notify: Notify | None = None) -> Path:
    """Merge ``.rrd`` part files into ``out`` (recording and blueprint stores).

    Uses ``rerun rrd merge --continue-on-error``; without the CLI (or if it fails) the recording
    chunks are re-logged through ``RrdReader``/``send_chunks`` with a fresh default blueprint.
    """
    notify = notify or _stderr
    parts = [Path(p) for p in parts]
    if not parts:
        raise HilError(f"no telemetry part files to merge into {out}")
    out = Path(out)
    tmp = out.with_name(f".{out.stem}.merging.rrd")
    binary = find_rerun_binary() if use_cli else None
    if binary is not None:
        env = dict(os.environ, RUST_LOG=os.environ.get("RUST_LOG", "warn"))
        try:
            proc = subprocess.run([binary, "rrd", "merge", "--continue-on-error", "-o", str(tmp),
                                   *map(str, parts)], stdin=subprocess.DEVNULL, capture_output=True,
                                  text=True, timeout=600, env=env)
            if proc.returncode == 0 and tmp.is_file():
                os.replace(tmp, out)
                return out
            notify(f"telemetry: 'rerun rrd merge' failed (status {proc.returncode}): "
                   f"{proc.stderr.strip()[-500:]}; merging in Python instead")
        except (OSError, subprocess.TimeoutExpired) as exc:
            notify(f"telemetry: 'rerun rrd merge' failed ({exc}); merging in Python instead")
    _merge_python(parts, tmp, app_id=app_id, recording_id=recording_id)
    os.replace(tmp, out)
    return out


def _merge_python(parts: Sequence[Path], out: Path, *, app_id: str, recording_id: str) -> None:
    from rerun.chunk import RrdReader

    rec = _new_stream(app_id, recording_id)
    rec.set_sinks(rr.FileSink(out), default_blueprint=default_blueprint())
    try:
        for part in parts:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                try:
                    reader = RrdReader(part)
                    stores = reader.recordings()
                except Exception:
                    continue  # an unreadable part (a child killed while opening it)
                for store in stores:
                    if store.recording_id == recording_id:
                        rec.send_chunks(reader.stream(store=store))
        rec.flush()
    finally:
        rec.disconnect()
