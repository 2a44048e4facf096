""":class:`Telemetry`: what a node logs through, with a cheap hot path and Rerun off the loop thread.

The node asks for its :class:`~hil.telemetry.groups.Group` objects once, before its loop, and
then only appends rows to them; :meth:`Telemetry.state` queues state changes. Everything Rerun
does happens in the flusher thread (:mod:`hil.telemetry.flusher`), which this class starts and
:meth:`Telemetry.close` stops, so the loop thread never waits on Rerun. The flusher keeps at most
``max_buffered_rows`` per group and drain, dropping (and counting) the oldest.
"""

from __future__ import annotations

import atexit
import itertools
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from ..errors import HilError
from ..timing import IdleWindow
from .blueprint import APP_ID
from .flusher import _Flusher, _Stream, _warm_up
from .groups import Group, _WallClockGroup

if TYPE_CHECKING:
    from .session import TelemetrySession

Notify = Callable[[str], None]

_time_ns = time.time_ns

# Each Rerun call and each chunk it writes costs about the same whatever its size, so the flush
# period sets most of the telemetry's CPU: a longer period costs less. Half a second is still
# live to a person watching.
DEFAULT_PERIOD_S = 0.5
DEFAULT_MAX_BUFFERED_ROWS = 100_000
DEFAULT_FLUSH_TIMEOUT_S = 1.0
DEFAULT_CLOSE_TIMEOUT_S = 5.0
_MAX_BUFFERED_STATES = 10_000


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class Telemetry(_Flusher):
    """Logs groups of scalars and node states to one or more Rerun sinks, off the caller's thread.

    Create it with :func:`open_telemetry` or :meth:`TelemetrySession.open`. The loops call
    :meth:`group` once and then only ``Group.append``; :meth:`state` for state changes.
    """

    enabled = True

    def __init__(self, node: str, streams: list[_Stream], *, recording_id: str, app_id: str = APP_ID,
                 period: float = DEFAULT_PERIOD_S, max_buffered_rows: int = DEFAULT_MAX_BUFFERED_ROWS,
                 flush_timeout: float = DEFAULT_FLUSH_TIMEOUT_S,
                 close_timeout: float = DEFAULT_CLOSE_TIMEOUT_S, notify: Notify | None = None) -> None:
        if period <= 0:
            raise ValueError("period must be positive")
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

    @property
    def groups(self) -> tuple[Group, ...]:
        """The groups asked for so far."""
        with self._groups_lock:
            return tuple(self._groups)

    def state(self, node: str, sim_time_ns: int, text: str, level: str = "INFO") -> None:
        """Log the node's state as text at ``/<node>/state`` (cheap; sent by the flusher)."""
        self._push_state((self._state_next(), sim_time_ns, _time_ns(), node, str(text), level))

    def pace_with(self, window: IdleWindow) -> None:
        """Do the flusher's work only while the caller's paced loop sleeps (see :class:`IdleWindow`).

        Each conversion and each send waits for an open window with room for it (its expected
        duration, from the pieces before); the final flush at close does not wait.
        """
        self._idle = window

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
