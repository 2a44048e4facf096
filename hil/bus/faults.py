"""Fault injection on any python-can bus: a wrapper around a node's bus that changes what the node
sends, and a babbling node.

    --fault KIND[:TARGET][:KEY=VALUE,...][@T0[-T1]]

TARGET is a DBC message (``ValveCommand``), or a signal for ``stuck`` and ``offset``
(``Position``). The fault applies to the frames of that message that the node sends, while the
node's own time (the plant's sim time, the controller's reference time) is in ``[T0, T1)``
(default: the whole run). The node that sends the message applies it: ``hil demo`` hands each
fault to that node. Random choices are seeded (``seed=``, default 0), so a run is reproducible.

====================  =============================================================================
``drop``              drop a frame with probability ``p`` (default 1), or every ``every``-th one
``burst-drop``        drop ``k`` consecutive frames (default 10) from T0 on
``delay``             send each frame ``ms`` later (``ms=2``), or uniform in a range (``ms=1-3``)
``reorder``           hold a frame and send it after the next one of the message
``duplicate``         send each frame twice (probability ``p``, default 1)
``repeat-counter``    send the frame with the previous frame's E2E counter, CRC valid
``corrupt``           flip one payload bit (not in the CRC byte): the CRC fails (probability ``p``)
``bad-dlc``           cut the frame to ``dlc`` bytes (default 4)
``stuck``             freeze a signal at its value at T0, CRC and counter valid: only physics can tell
``offset``            add ``by`` (the signal's unit) to a signal, CRC and counter valid
``flood``             a babbling node: ``id`` (default 0x001, above every DBC ID in priority) at
                      ``rate`` frames per second (default 2000), random 8-byte payloads, sent from
                      the process of ``node`` (plant, the default, or controller)
====================  =============================================================================

Process faults are ``hil demo``'s (see :mod:`hil.demo`): ``kill:NODE@T``, ``stop:NODE@T:MS``,
``restart:NODE@T``. Every injected fault is counted (:meth:`FaultyBus.stats`).
"""

from __future__ import annotations

import contextlib
import heapq
import math
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from ..errors import HilError
from .codec import Codec, crc8_profile2

FRAME_KINDS = ("drop", "burst-drop", "delay", "reorder", "duplicate", "repeat-counter", "corrupt", "bad-dlc",
               "stuck", "offset", "flood")
PROCESS_KINDS = ("kill", "stop", "restart")
PARAMS = {  # kind: {parameter: default}; a range "A-B" is allowed for delay's ms
    "drop": {"p": 1.0, "every": 0.0}, "burst-drop": {"k": 10.0}, "delay": {"ms": 1.0}, "reorder": {},
    "duplicate": {"p": 1.0}, "repeat-counter": {}, "corrupt": {"p": 1.0}, "bad-dlc": {"dlc": 4.0},
    "stuck": {}, "offset": {"by": 0.0}, "flood": {"id": 1.0, "rate": 2000.0, "node": 0.0},
}
NODES = ("plant", "controller")


@dataclass
class FaultSpec:
    """One ``--fault``: its kind, target, parameters and time window."""

    text: str
    kind: str
    target: str | None = None  # message, signal, or (process faults) node
    params: dict[str, float] = field(default_factory=dict)
    t0: float = 0.0
    t1: float = math.inf
    message: str | None = None  # the DBC message whose frames it changes
    signal: str | None = None  # stuck, offset: the signal
    sender: str | None = None  # the DBC node that applies it ("Plant", "Controller")
    ms_range: tuple[float, float] | None = None  # delay
    duration_ms: float = 0.0  # stop

    @property
    def is_process(self) -> bool:
        return self.kind in PROCESS_KINDS

    def active(self, t: float) -> bool:
        return self.t0 <= t < self.t1


def _number(text: str, what: str, spec: str) -> float:
    try:
        return float(int(text, 0)) if text.lower().startswith("0x") else float(text)
    except ValueError:
        raise HilError(f"--fault {spec!r}: {what} must be a number, got {text!r}") from None


def parse_fault(text: str, db) -> FaultSpec:
    """Parse one ``--fault`` against the DBC; a clear :class:`HilError` for anything wrong."""
    head, _, window = text.partition("@")
    parts = [p for p in head.split(":") if p]
    if not parts:
        raise HilError(f"--fault {text!r}: no fault kind; kinds: {', '.join(FRAME_KINDS + PROCESS_KINDS)}")
    kind = parts[0]
    if kind not in FRAME_KINDS + PROCESS_KINDS:
        raise HilError(f"--fault {text!r}: unknown kind {kind!r}; kinds: {', '.join(FRAME_KINDS + PROCESS_KINDS)}")
    spec = FaultSpec(text=text, kind=kind)
    if spec.is_process:
        return _process_fault(spec, parts, window)
    for part in parts[1:]:
        if "=" in part:
            for item in part.split(","):
                key, eq, value = item.partition("=")
                if not eq or key not in PARAMS[kind]:
                    raise HilError(f"--fault {text!r}: {kind} takes {', '.join(PARAMS[kind]) or 'no parameters'}, "
                                   f"not {item!r}")
                if kind == "delay" and key == "ms" and "-" in value:
                    lo, hi = value.split("-", 1)
                    spec.ms_range = (_number(lo, "ms", text), _number(hi, "ms", text))
                elif kind == "flood" and key == "node":
                    if value not in NODES:
                        raise HilError(f"--fault {text!r}: node= is plant or controller, not {value!r}")
                    spec.params[key] = float(NODES.index(value))
                else:
                    spec.params[key] = _number(value, key, text)
        elif spec.target is None:
            spec.target = part
        else:
            raise HilError(f"--fault {text!r}: more than one target ({spec.target!r}, {part!r})")
    spec.params = {**PARAMS[kind], **spec.params}
    if window:
        lo, dash, hi = window.partition("-")
        spec.t0 = _number(lo, "the window's start", text)
        spec.t1 = _number(hi, "the window's end", text) if dash else math.inf
        if not spec.t1 > spec.t0:
            raise HilError(f"--fault {text!r}: the window @T0-T1 must end after it starts")
    _resolve_target(spec, db)
    _check_values(spec)
    return spec


def _process_fault(spec: FaultSpec, parts: list[str], window: str) -> FaultSpec:
    text = spec.text
    if len(parts) != 2 or parts[1] not in NODES:
        raise HilError(f"--fault {text!r}: {spec.kind} names a node: {spec.kind}:plant@T or {spec.kind}:controller@T")
    spec.target = parts[1]
    at, _, ms = window.partition(":")
    if not at:
        raise HilError(f"--fault {text!r}: give the time, {spec.kind}:{spec.target}@T")
    spec.t0 = _number(at, "the time", text)
    if spec.kind == "stop":
        if not ms:
            raise HilError(f"--fault {text!r}: give how long, stop:{spec.target}@T:MS")
        spec.duration_ms = _number(ms, "MS", text)
        if spec.duration_ms <= 0:
            raise HilError(f"--fault {text!r}: the stop must last more than 0 ms")
    elif ms:
        raise HilError(f"--fault {text!r}: only stop takes a duration")
    return spec


def _resolve_target(spec: FaultSpec, db) -> None:
    text, kind = spec.text, spec.kind
    names = {m.name: m for m in db.messages}
    if kind == "flood":
        if spec.target is not None:
            raise HilError(f"--fault {text!r}: flood takes no target, only id=, rate= and node=")
        spec.sender = "Controller" if spec.params["node"] == 1 else "Plant"
        return
    if spec.target is None:
        raise HilError(f"--fault {text!r}: name the message (or, for {kind}, the signal), e.g. {kind}:ValveCommand")
    if kind in ("stuck", "offset"):
        owners = [m for m in db.messages if any(s.name == spec.target for s in m.signals)]
        if not owners or spec.target.startswith("E2E_"):
            raise HilError(f"--fault {text!r}: {spec.target!r} is not a signal of the DBC")
        spec.signal, message = spec.target, owners[0]
    else:
        message = names.get(spec.target)
        if message is None:
            raise HilError(f"--fault {text!r}: {spec.target!r} is not a DBC message ({', '.join(names)})")
    spec.message = message.name
    spec.sender = message.senders[0]


def _check_values(spec: FaultSpec) -> None:
    p = spec.params
    bad = None
    if "p" in p and not 0 < p["p"] <= 1:
        bad = "p must be in (0, 1]"
    elif spec.kind == "drop" and p["every"] not in (0,) and (p["every"] < 2 or p["every"] != int(p["every"])):
        bad = "every must be a whole number of 2 or more"
    elif spec.kind == "burst-drop" and (p["k"] < 1 or p["k"] != int(p["k"])):
        bad = "k must be a whole number of 1 or more"
    elif spec.kind == "bad-dlc" and not (0 <= p["dlc"] <= 7 and p["dlc"] == int(p["dlc"])):
        bad = "dlc must be 0 to 7 (the DBC's frames have 8 bytes)"
    elif spec.kind == "delay" and (min(spec.ms_range or (p["ms"],)) < 0 or
                                   (spec.ms_range is not None and spec.ms_range[1] < spec.ms_range[0])):
        bad = "ms must be zero or more (a range low-high)"
    elif spec.kind == "flood" and (not 0 < p["rate"] <= 20000 or not 0 <= p["id"] <= 0x7FF):
        bad = "rate must be in (0, 20000] frames per second and id an 11-bit ID"
    if bad:
        raise HilError(f"--fault {spec.text!r}: {bad}")


class FaultyBus:
    """A node's bus with faults applied to what it sends. Receiving passes through unchanged.

    ``sim_time`` (set by the node) says where in its run the node is; ``on_wire`` (set by the
    node's port) is told of every frame that really goes out, so echoes are still recognised.
    """

    on_wire: Callable[[can.Message], object] | None = None

    def __init__(self, bus: can.BusABC, specs: list[FaultSpec], codec: Codec, seed: int = 0) -> None:
        self.bus = bus
        self.specs = specs
        self.codec = codec
        self.sim_time: Callable[[], float] = lambda: 0.0
        self.injected = [0] * len(specs)
        self._rng = random.Random(seed)
        self._seen = [0] * len(specs)  # target frames seen in the window (every=, burst-drop)
        self._stuck: dict[int, float] = {}  # spec index -> the frozen value
        self._last_counter: dict[int, int] = {}  # arbitration ID -> E2E counter of the last frame sent
        self._held: dict[int, can.Message] = {}  # reorder: spec index -> the frame held
        self._delayed: list[tuple[float, int, can.Message]] = []
        self._lock = threading.Condition()
        self._stop = threading.Event()
        self._threads = []
        by_id = {codec.frame_id(n): n for n in codec.tx_names}
        self._targets = [codec.frame_id(s.message) if s.message else None for s in specs]
        self._by_id = by_id
        if any(s.kind == "delay" for s in specs):
            self._start(self._delay_loop, "fault-delay")
        for i, s in enumerate(specs):
            if s.kind == "flood":
                self._start(lambda i=i: self._flood_loop(i), "fault-flood")

    def _start(self, target, name: str) -> None:
        t = threading.Thread(target=target, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    # -- python-can's bus interface, as BusPort uses it ---------------------------------------

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.bus.recv(timeout)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        t = self.sim_time()
        frames = [msg]
        for i, spec in enumerate(self.specs):
            if self._targets[i] != msg.arbitration_id or not spec.active(t):
                continue
            frames = [f for m in frames for f in self._apply(i, spec, m)]
        for m in frames:
            self._put(m)

    def shutdown(self) -> None:
        self._stop.set()
        with self._lock:
            self._lock.notify_all()
        for t in self._threads:
            t.join(1.0)
        self.bus.shutdown()

    # -- the faults ---------------------------------------------------------------------------

    def _apply(self, i: int, spec: FaultSpec, msg: can.Message) -> list[can.Message]:
        kind, p = spec.kind, spec.params
        self._seen[i] += 1
        hit = "p" not in p or p["p"] >= 1 or self._rng.random() < p["p"]
        if kind == "drop":
            hit = self._seen[i] % int(p["every"]) == 0 if p["every"] else hit
            return self._count(i, []) if hit else [msg]
        if kind == "burst-drop":
            return self._count(i, []) if self._seen[i] <= p["k"] else [msg]
        if not hit:
            return [msg]
        if kind == "duplicate":
            return self._count(i, [msg, _copy(msg)])
        if kind == "corrupt":
            data = bytearray(msg.data)
            bit = self._rng.randrange(8, 8 * len(data))  # not in byte 0, the CRC
            data[bit // 8] ^= 1 << (bit % 8)
            return self._count(i, [_copy(msg, data)])
        if kind == "bad-dlc":
            return self._count(i, [_copy(msg, bytes(msg.data[: int(p["dlc"])]))])
        if kind == "repeat-counter":
            last = self._last_counter.get(msg.arbitration_id)
            if last is None:
                return [msg]
            data = bytearray(msg.data)
            data[1] = (data[1] & 0xF0) | last
            data[0] = crc8_profile2(data, self.codec.data_id(spec.message))
            return self._count(i, [_copy(msg, data)])
        if kind in ("stuck", "offset"):
            return self._count(i, [self._falsify(i, spec, msg)])
        if kind == "delay":
            lo, hi = spec.ms_range or (p["ms"], p["ms"])
            due = time.perf_counter() + 1e-3 * (lo if hi == lo else self._rng.uniform(lo, hi))
            with self._lock:
                heapq.heappush(self._delayed, (due, id(msg), msg))
                self._lock.notify()
            return self._count(i, [])
        if kind == "reorder":
            held = self._held.pop(i, None)
            if held is None:
                self._held[i] = msg
                return []
            return self._count(i, [msg, held])
        return [msg]

    def _count(self, i: int, frames: list[can.Message]) -> list[can.Message]:
        self.injected[i] += 1
        return frames

    def _falsify(self, i: int, spec: FaultSpec, msg: can.Message) -> can.Message:
        """The frame with one signal frozen or biased, re-encoded with its counter and a valid CRC."""
        message = self.codec.message(spec.message)
        values = message.decode(bytes(msg.data), decode_choices=False)
        if spec.kind == "stuck":
            values[spec.signal] = self._stuck.setdefault(i, values[spec.signal])
        else:
            values[spec.signal] += spec.params["by"]
        data = bytearray(message.encode(values, strict=False, padding=False))
        data[0] = crc8_profile2(data, self.codec.data_id(spec.message))
        return _copy(msg, data)

    def _put(self, msg: can.Message) -> None:
        self.bus.send(msg)
        if len(msg.data) >= 2:
            self._last_counter[msg.arbitration_id] = msg.data[1] & 0x0F
        if self.on_wire is not None:
            self.on_wire(msg)

    def _delay_loop(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                while not self._delayed and not self._stop.is_set():
                    self._lock.wait(0.1)
                if self._stop.is_set():
                    return
                due, _, msg = self._delayed[0]
                left = due - time.perf_counter()
                if left > 0:
                    self._lock.wait(left)
                    continue
                heapq.heappop(self._delayed)
            with contextlib.suppress(can.CanError, OSError):  # a late frame lost is part of the fault
                self._put(msg)

    def _flood_loop(self, i: int) -> None:
        spec = self.specs[i]
        period = 1.0 / spec.params["rate"]
        next_at = time.perf_counter()
        frame_id = int(spec.params["id"])
        while not self._stop.wait(max(0.0, next_at - time.perf_counter())):
            next_at += period
            if not spec.active(self.sim_time()):
                next_at = max(next_at, time.perf_counter())
                continue
            msg = can.Message(arbitration_id=frame_id, is_extended_id=False,
                              data=bytes(self._rng.getrandbits(8) for _ in range(8)))
            with contextlib.suppress(can.CanError, OSError):
                self.bus.send(msg)
                self.injected[i] += 1

    def stats(self) -> list[dict]:
        return [{"fault": s.text, "kind": s.kind, "message": s.message, "injected": n}
                for s, n in zip(self.specs, self.injected, strict=True)]


def _copy(msg: can.Message, data: bytes | bytearray | None = None) -> can.Message:
    data = bytes(msg.data if data is None else data)
    return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id, data=data,
                       dlc=len(data), is_fd=msg.is_fd)
