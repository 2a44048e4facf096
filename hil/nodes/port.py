"""A node's port on the bus: send and receive DBC messages, count everything, never raise.

The port is the only place where a node touches python-can. It encodes and decodes through the
node's :class:`~hil.bus.codec.Codec`, tells the node's own echoes from another sender of its IDs
(:class:`SentLog`), counts send failures instead of raising them into the control loop, and keeps
frame and bit counts for the frames-per-second and bus-load figures.
"""

from __future__ import annotations

import logging
import signal
import time
from collections import deque
from collections.abc import Callable

import can

from ..bus.codec import Codec

LOG = logging.getLogger(__name__)

EMPTY = False  # poll() found no frame at all (None: a frame came but was not accepted)
BUSY_POLL_S = 300e-6  # with busy polling: spin this long on the socket before sleeping in select
MAX_STAMP_AGE_S = 1.0  # a receive timestamp older than this (or in the future) is not trusted
STAMP_TOLERANCE_S = 2e-5  # time.time() against the kernel's stamp, and the two clocks read back to back


class SentLog:
    """The frames a node put on the wire lately, to tell its own echoes from another sender.

    udp_multicast hands a sender its own frames back, and python-can cannot tell them from another
    process's frames with the same ID; SocketCAN hands back none. A received frame with one of the
    node's IDs is its echo when it equals, byte for byte, one it sent and has not seen back yet;
    anything else is a second sender of its IDs (a misconfigured or babbling node), rejected as
    ``foreign_sender``. Works on every interface: without echoes the log just ages out.
    """

    def __init__(self, size: int = 256) -> None:
        self._frames: deque[tuple[int, bytes]] = deque(maxlen=size)

    def add(self, msg: can.Message) -> None:
        self._frames.append((msg.arbitration_id, bytes(msg.data)))

    def is_echo(self, msg: can.Message) -> bool:
        key = (msg.arbitration_id, bytes(msg.data))
        frames = self._frames
        if frames and frames[0] == key:  # echoes come back in order: almost always the oldest
            frames.popleft()
            return True
        try:
            frames.remove(key)
        except ValueError:
            return False
        return True


class BusPort:
    def __init__(self, bus: can.BusABC, codec: Codec, clock: Callable[[], float] = time.perf_counter) -> None:
        self.bus = bus
        self.codec = codec
        self.clock = clock
        self.sent_log = SentLog()
        codec.is_echo = self.sent_log.is_echo
        # a bus layer that changes or holds frames (hil.bus.faults) logs what it really puts on the wire
        self._log_sends = getattr(bus, "on_wire", False) is None
        if self._log_sends:
            bus.on_wire = self.sent_log.add
        self.sent: dict[str, int] = {name: 0 for name in codec.tx_names}
        self.received: dict[str, int] = {}
        self.tx_errors = 0
        self.rx_errors = 0
        self.last_timestamp = 0.0  # receive timestamp of the last frame polled (python-can's, time.time() scale)
        self.bits = 0  # bits on the wire of every frame seen (sent, or received from others)
        self.frames = 0
        self._tx_error_logged = False

    def send(self, name: str, signals: dict) -> can.Message | None:
        msg = self.codec.encode(name, signals)
        if msg is None:
            return None
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            self.tx_errors += 1
            if not self._tx_error_logged:
                self._tx_error_logged = True
                LOG.warning("%s: sending %s failed (%s); further failures only counted", self.codec.node, name, exc)
            return None
        if not self._log_sends:
            self.sent_log.add(msg)
        self.sent[name] += 1
        self.frames += 1
        self.bits += Codec.frame_bits(msg)
        return msg

    def arrival(self) -> float:
        """When the last polled frame reached this node's interface, on the port's clock.

        A node that the host held up takes a queued frame late; the frame's receive timestamp
        (python-can's, on the ``time.time()`` scale: the kernel's for udp_multicast and SocketCAN,
        the adapter's for most hardware) still says when it came. It is carried over to the
        port's clock by reading both clocks back to back (again if something came between the
        reads). A timestamp that is older than MAX_STAMP_AGE_S or lies in the future (an
        interface with its own time base, a clock step) is not used: the frame then counts as
        arriving now.
        """
        clock = self.clock
        for _ in range(3):
            w0 = time.time()
            now = clock()
            w1 = time.time()
            if w1 - w0 <= STAMP_TOLERANCE_S:
                break
        age = 0.5 * (w0 + w1) - self.last_timestamp
        if -STAMP_TOLERANCE_S <= age <= MAX_STAMP_AGE_S:
            return now - max(age, 0.0)
        return now

    def last_counter(self, msg: can.Message) -> int:
        """The alive counter of a frame this port sent (E2E profile 2: low nibble of byte 1)."""
        return msg.data[1] & 0x0F

    def poll(self, timeout: float) -> tuple[str, dict] | None | bool:
        """Receive one frame, waiting at most ``timeout`` s.

        Returns the accepted ``(name, signals)``, None for a frame that was not accepted (own,
        unknown or rejected: counted by the codec), or EMPTY when no frame came.
        """
        try:
            msg = self.bus.recv(timeout)
        except (can.CanError, OSError) as exc:
            self.rx_errors += 1
            LOG.warning("%s: receive failed: %s", self.codec.node, exc)
            return EMPTY
        if msg is None:
            return EMPTY
        self.last_timestamp = msg.timestamp
        own_before = self.codec.stats.own_frame
        decoded = self.codec.decode(msg)
        if self.codec.stats.own_frame == own_before:
            self.frames += 1
            self.bits += Codec.frame_bits(msg)
        if decoded is not None:
            name = decoded[0]
            self.received[name] = self.received.get(name, 0) + 1
        return decoded

    def drain(self, handle: Callable[[tuple[str, dict]], object], limit: int | None = None) -> int:
        """Hand every frame already received and accepted to ``handle``, without waiting.

        ``limit``: take at most this many frames (the rest stay queued for the next call).
        Returns how many frames were taken (accepted or not).
        """
        n = 0
        while (limit is None or n < limit) and (decoded := self.poll(0.0)) is not EMPTY:
            n += 1
            if decoded is not None:
                handle(decoded)
        return n

    def wait_for(self, handle: Callable[[tuple[str, dict]], bool], deadline: float, busy_poll: bool) -> bool:
        """Hand accepted frames to ``handle`` until it returns True (True) or ``deadline`` passes (False).

        Busy polling spins only briefly, then sleeps in select: fast when the answer is quick, and
        it yields the core when the other node is not running (2 cores, other load).
        """
        clock = self.clock
        spin_until = clock() + BUSY_POLL_S if busy_poll else 0.0
        while True:
            now = clock()
            remaining = deadline - now
            if remaining <= 0:
                return False
            decoded = self.poll(0.0 if now < spin_until else remaining)
            if decoded and handle(decoded):
                return True

    def heartbeat_until(self, heartbeat: Callable[[], object], handle: Callable[[tuple[str, dict]], bool],
                        timeout: float, cycle: float, busy_poll: bool = False) -> bool:
        """Call ``heartbeat`` every ``cycle`` s and hand frames to ``handle`` until it returns True
        (True) or ``timeout`` s have passed (False): how a lockstep node announces itself until
        the other one answers."""
        clock = self.clock
        end = clock() + timeout
        while True:
            heartbeat()
            now = clock()
            if now >= end:
                return False
            if self.wait_for(handle, min(end, now + cycle), busy_poll):
                return True

    def summary(self) -> dict:
        stats = self.codec.stats.as_dict()
        return {
            "sent": dict(self.sent),
            "sent_total": sum(self.sent.values()),
            "received": dict(self.received),
            "received_total": sum(self.received.values()),
            "rejected_total": self.codec.stats.rejected,
            "tx_errors": self.tx_errors,
            "rx_errors": self.rx_errors,
            "codec": stats,
        }

    def close(self) -> None:
        try:
            self.bus.shutdown()
        except Exception as exc:  # noqa: BLE001 - shutting down must not hide the run's result
            LOG.debug("bus shutdown: %s", exc)


class RateMeter:
    """Frames per second and bus load over a sliding window, from a port's running counts."""

    def __init__(self, port: BusPort, bitrate: int) -> None:
        self.port = port
        self.bitrate = bitrate
        self._t = None
        self._frames = 0
        self._bits = 0

    def sample(self, now: float) -> tuple[float, float]:
        """(frames per second, bus load in percent) since the previous sample."""
        if self._t is None or now <= self._t:
            self._t, self._frames, self._bits = now, self.port.frames, self.port.bits
            return 0.0, 0.0
        dt = now - self._t
        fps = (self.port.frames - self._frames) / dt
        load = 100.0 * (self.port.bits - self._bits) / (self.bitrate * dt)
        self._t, self._frames, self._bits = now, self.port.frames, self.port.bits
        return fps, load


class CycleTimer:
    """When a cyclic frame (status, heartbeat) is due.

    In real time the node's steps are the wall clock, so the frame goes every ``cycle / step``
    steps. In lockstep the simulation runs many times faster than the wall clock, while the DBC's
    cycle times are bus time: the frame then goes every ``cycle`` seconds of wall-clock time, so
    the bus load stays what the catalogue says and the loop is not slowed by frames nobody waits for.
    """

    def __init__(self, cycle_s: float, step_s: float, wall_clock: bool) -> None:
        self.cycle_s = cycle_s
        self.every = max(1, round(cycle_s / step_s))
        self.wall_clock = wall_clock
        self._next = None

    def due(self, step: int, now: float) -> bool:
        if not self.wall_clock:
            return step % self.every == 0
        if self._next is None or now >= self._next:
            self._next = now + self.cycle_s
            return True
        return False


class StopRequested(BaseException):
    """SIGTERM or SIGINT: leave the loop, write the summary, exit.

    A BaseException, like KeyboardInterrupt: the codec and the port catch every Exception so that
    a bad frame never breaks the loop, and they must not swallow a stop request as well.
    """


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


def install_stop_handlers() -> None:
    """Turn SIGTERM and SIGINT into StopRequested so a node always writes its summary.

    Only the first signal stops the node; later ones are ignored, so that the stop that usually
    follows (the terminal's SIGINT, then the SIGTERM of ``hil demo``) cannot interrupt the summary
    being written. ``hil demo`` starts its nodes with these signals blocked (no KeyboardInterrupt
    traceback while a node is still importing): they are unblocked here, and one that arrived
    meanwhile is delivered now, as StopRequested.
    """

    def ignore(signum, frame):
        pass  # not SIG_IGN: CPython turns a signal already pending then into an OSError

    def handler(signum, frame):
        for sig in STOP_SIGNALS:
            signal.signal(sig, ignore)
        raise StopRequested(signal.Signals(signum).name)

    for sig in STOP_SIGNALS:
        signal.signal(sig, handler)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
