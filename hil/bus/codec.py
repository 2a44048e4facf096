"""Encode and decode CAN frames through the DBC, with AUTOSAR E2E profile-2 protection.

The DBC and each message's layout are in :mod:`hil.bus.dbc`, the E2E CRC in :mod:`hil.bus.e2e`.

A :class:`Codec` belongs to one node. It keeps one alive counter per transmitted message and the
last accepted counter per received message, so a process uses one codec for its node.

Neither :meth:`Codec.encode` nor :meth:`Codec.decode` raises: a frame that cannot be encoded or
is not accepted gives ``None`` and is counted in :attr:`Codec.stats`.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
import time
from collections.abc import Mapping
from typing import Any

import can
import cantools
import cantools.database

from hil.errors import HilError

from .dbc import (
    BITRATE_ATTRIBUTE,
    COUNTER_SIGNAL,
    CRC_SIGNAL,
    DATA_ID_ATTRIBUTE,
    DEFAULT_DBC_PATH,
    _attribute,
    _MessageSpec,
    load_database,
)
from .e2e import crc8_profile2

__all__ = [
    "DEFAULT_DBC_PATH",
    "REJECTION_REASONS",
    "Codec",
    "CodecStats",
    "crc8_profile2",
    "load_database",
]

LOG = logging.getLogger(__name__)


def _always(msg: object) -> bool:
    return True

#: Reasons a received frame is not accepted, in the order they are checked after the frame type.
#: ``own_frame`` is not among them: a node's own frames coming back are ignored, not rejected;
#: ``foreign_sender`` is a frame with one of the node's own IDs that the node did not send.
REJECTION_REASONS = (
    "error_frame",
    "remote_frame",
    "extended_id",
    "fd_frame",
    "unknown_id",
    "bad_length",
    "bad_crc",
    "counter_repeat",
    "counter_gap",
    "out_of_range",
    "decode_error",
    "foreign_sender",
)

_REJECT_LOG_INTERVAL_S = 1.0


# --------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(slots=True)
class CodecStats:
    """Counters of one codec. All fields are ints; :attr:`rejected` sums the rejection reasons."""

    rx_accepted: int = 0
    own_frame: int = 0
    error_frame: int = 0
    remote_frame: int = 0
    extended_id: int = 0
    fd_frame: int = 0
    unknown_id: int = 0
    bad_length: int = 0
    bad_crc: int = 0
    counter_repeat: int = 0
    counter_gap: int = 0
    out_of_range: int = 0
    decode_error: int = 0  # cantools failed after all checks passed: a bug, stays 0
    foreign_sender: int = 0  # a frame with one of this node's own IDs that it did not send
    tx_sent: int = 0  # frames encoded (the codec does not see whether the bus send succeeded)
    tx_clamped: int = 0  # signal values clamped to the DBC range, one per signal per frame
    tx_invalid: int = 0  # encode calls refused (NaN/inf, missing signal, unknown message)

    @property
    def rejected(self) -> int:
        return (self.error_frame + self.remote_frame + self.extended_id + self.fd_frame
                + self.unknown_id + self.bad_length + self.bad_crc + self.counter_repeat
                + self.counter_gap + self.out_of_range + self.decode_error + self.foreign_sender)

    def as_dict(self) -> dict[str, int]:
        result = dataclasses.asdict(self)
        result["rejected"] = self.rejected
        return result


# --------------------------------------------------------------------------------------------
# Codec
# --------------------------------------------------------------------------------------------

class Codec:
    """DBC codec of one node: encodes the node's frames, decodes and checks everything else."""

    def __init__(self, node: str, db: cantools.database.can.Database | None = None,
                 dbc_path: str | pathlib.Path | None = None) -> None:
        self.db = db if db is not None else load_database(dbc_path)
        node_names = [n.name for n in self.db.nodes]
        if node not in node_names:
            raise HilError(f"node {node!r} is not in the DBC (nodes: {', '.join(node_names)})")
        self.node = node
        #: whether a received frame with one of this node's IDs is the echo of a frame it sent (the
        #: node's bus port tells: :class:`hil.nodes.port.SentLog`); without a port, every one is
        self.is_echo = _always

        self._by_name: dict[str, _MessageSpec] = {}
        self._by_id: dict[int, _MessageSpec] = {}
        data_ids: dict[int, str] = {}
        for message in self.db.messages:
            spec = _MessageSpec(self.db, message, node)
            if spec.data_id in data_ids:
                raise HilError(f"DBC messages {data_ids[spec.data_id]} and {spec.name} share "
                               f"{DATA_ID_ATTRIBUTE} {spec.data_id}")
            data_ids[spec.data_id] = spec.name
            self._by_name[spec.name] = spec
            self._by_id[spec.frame_id] = spec

        bitrate = _attribute(self.db, self.db, BITRATE_ATTRIBUTE)
        if not isinstance(bitrate, int) or bitrate <= 0:
            raise HilError(f"DBC has no valid network attribute {BITRATE_ATTRIBUTE}")
        self.bitrate: int = bitrate

        #: IDs of the frames this node transmits.
        self.tx_ids: frozenset[int] = frozenset(s.frame_id for s in self._by_name.values() if s.own)
        #: Names of the messages this node transmits.
        self.tx_names: tuple[str, ...] = tuple(s.name for s in self._by_name.values() if s.own)
        #: Names of the messages this node receives.
        self.rx_names: tuple[str, ...] = tuple(s.name for s in self._by_name.values() if not s.own)

        self.stats = CodecStats()
        self._tx_invalid_logged: set[str] = set()
        self._tx_clamp_logged: set[tuple[str, str]] = set()
        self._rx_log_next: dict[str, float] = {}
        self._rx_log_suppressed: dict[str, int] = {}

    # ---------------------------------------------------------------------------- look-ups

    def message(self, name: str) -> Any:
        """The cantools message object of ``name`` (KeyError if unknown)."""
        return self._by_name[name].message

    def cycle_time_s(self, name: str) -> float:
        """Cycle time of message ``name`` in seconds, from ``GenMsgCycleTime`` (KeyError if unknown)."""
        return self._by_name[name].cycle_time_s

    def frame_id(self, name: str) -> int:
        """Arbitration ID of message ``name`` (KeyError if unknown)."""
        return self._by_name[name].frame_id

    def name_of(self, frame_id: int) -> str | None:
        """Message name of an arbitration ID, or None."""
        spec = self._by_id.get(frame_id)
        return None if spec is None else spec.name

    def data_id(self, name: str) -> int:
        """E2E data ID of message ``name``."""
        return self._by_name[name].data_id

    def max_delta(self, name: str) -> int:
        """E2E_MaxDeltaCounter of message ``name``."""
        return self._by_name[name].max_delta

    @staticmethod
    def frame_bits(msg: can.Message) -> int:
        """Worst-case bit count of a classic CAN frame on the wire, including the bit stuffing
        bound (Davis et al. 2007): SOF..CRC plus delimiters, ACK, EOF and 3 bits intermission.
        135 bits for an 8-byte standard frame. CAN FD frames are estimated as classic ones."""
        n = 0 if msg.is_remote_frame else len(msg.data or b"")
        g = 54 if msg.is_extended_id else 34
        return g + 8 * n + 13 + (g + 8 * n - 1) // 4

    # ---------------------------------------------------------------------------- encode

    def encode(self, name: str, signals: Mapping[str, float]) -> can.Message | None:
        """Encode message ``name`` from its payload signals (physical values).

        Fills ``E2E_Counter`` (this codec's alive counter of the message, 0..15 wrapping) and
        ``E2E_CRC``. A value that would encode outside the DBC range is clamped to the range
        edge and counted in ``stats.tx_clamped``. NaN/inf, a non-number, a missing signal or an
        unknown message name gives ``None`` and counts ``stats.tx_invalid``. Never raises.
        Extra keys in ``signals`` are ignored.
        """
        try:
            spec = self._by_name[name]
            raw = spec.tx_raw
            clamped = 0
            for sig_name, scale, offset, lo, hi in spec.tx_signals:
                r = round((signals[sig_name] - offset) / scale)  # ValueError/OverflowError on NaN/inf
                if r < lo or r > hi:
                    r = lo if r < lo else hi
                    clamped += 1
                    self._log_clamp(name, sig_name)
                raw[sig_name] = r
            counter = spec.tx_counter
            raw[COUNTER_SIGNAL] = counter
            data = bytearray(spec.pack(raw))
            data[0] = crc8_profile2(data, spec.data_id)
        except Exception as exc:  # noqa: BLE001 - never raise into the caller's loop
            self.stats.tx_invalid += 1
            if name not in self._tx_invalid_logged:
                self._tx_invalid_logged.add(name)
                LOG.warning("cannot encode %s (%s: %s); frames refused, counted in tx_invalid",
                            name, type(exc).__name__, exc)
            return None
        spec.tx_counter = (counter + 1) & 0x0F
        stats = self.stats
        stats.tx_sent += 1
        if clamped:
            stats.tx_clamped += clamped
        return can.Message(arbitration_id=spec.frame_id, data=data, is_extended_id=False,
                           is_fd=False, dlc=spec.length)

    def _log_clamp(self, name: str, sig_name: str) -> None:
        key = (name, sig_name)
        if key not in self._tx_clamp_logged:
            self._tx_clamp_logged.add(key)
            LOG.info("%s.%s outside its DBC range: clamped (further clamps only counted)", name, sig_name)

    # ---------------------------------------------------------------------------- decode

    def decode(self, msg: can.Message) -> tuple[str, dict[str, float]] | None:
        """Check and decode a received frame.

        Returns ``(message name, {signal: physical value})`` including ``E2E_Counter`` (the
        ``E2E_CRC`` is checked and dropped), or ``None`` when the frame is not accepted; the
        reason is counted in :attr:`stats`. Scaled signals come back as floats, unscaled ones
        (counters, states, flags) as ints. Never raises.

        E2E: the first frame of an ID is accepted whatever its counter. A counter equal to the
        last accepted one is a repeat; a counter advanced by more than ``E2E_MaxDeltaCounter`` is
        a gap and rejected; the receiver re-synchronises when the next frame continues from the
        rejected one (after a real loss), while a single stray frame leaves the sequence as it
        was. Only accepted frames move the sequence on: a frame rejected as out of range does not.
        """
        stats = self.stats
        try:
            if msg.is_error_frame:
                return self._reject("error_frame", msg)
            if msg.is_remote_frame:
                return self._reject("remote_frame", msg)
            if msg.is_extended_id:
                return self._reject("extended_id", msg)
            if msg.is_fd:
                return self._reject("fd_frame", msg)
            spec = self._by_id.get(msg.arbitration_id)
            if spec is None:
                return self._reject("unknown_id", msg)
            if spec.own:  # the node's own frame coming back, or another sender of its IDs
                if self.is_echo(msg):
                    stats.own_frame += 1
                    return None
                return self._reject("foreign_sender", msg)
            data = msg.data
            if data is None or len(data) != spec.length or msg.dlc != spec.length:
                return self._reject("bad_length", msg)
            if crc8_profile2(data, spec.data_id) != data[0]:
                return self._reject("bad_crc", msg)
            counter = data[1] & 0x0F
            last = spec.rx_last_counter
            if last is not None:
                delta = (counter - last) & 0x0F
                if delta == 0:
                    return self._reject("counter_repeat", msg)
                if delta > spec.max_delta:
                    # Frames were lost, or this one is foreign. Re-synchronise only when the next
                    # frame continues from it, so a single stray frame cannot break the sequence.
                    candidate = spec.rx_candidate
                    spec.rx_candidate = counter
                    if candidate is None or not 0 < ((counter - candidate) & 0x0F) <= spec.max_delta:
                        return self._reject("counter_gap", msg)

            values = spec.unpack(data)
            del values[CRC_SIGNAL]
            for sig_name, scale, offset, lo, hi, identity in spec.rx_signals:
                r = values[sig_name]
                if r < lo or r > hi:
                    return self._reject("out_of_range", msg)
                if not identity:
                    values[sig_name] = r * scale + offset
            # Only an accepted frame moves the sequence on.
            spec.rx_last_counter = counter
            spec.rx_candidate = None
        except Exception as exc:  # noqa: BLE001 - never raise into the caller's loop
            LOG.debug("decode of %r failed: %s: %s", msg, type(exc).__name__, exc)
            return self._reject("decode_error", msg)
        stats.rx_accepted += 1
        return spec.name, values

    def _reject(self, reason: str, msg: Any) -> None:
        stats = self.stats
        setattr(stats, reason, getattr(stats, reason) + 1)
        if LOG.isEnabledFor(logging.DEBUG):
            now = time.monotonic()
            if now >= self._rx_log_next.get(reason, 0.0):
                suppressed = self._rx_log_suppressed.get(reason, 0)
                self._rx_log_next[reason] = now + _REJECT_LOG_INTERVAL_S
                self._rx_log_suppressed[reason] = 0
                LOG.debug("%s frame rejected: %s: %r%s", self.node, reason, msg,
                          f" ({suppressed} more since the last report)" if suppressed else "")
            else:
                self._rx_log_suppressed[reason] = self._rx_log_suppressed.get(reason, 0) + 1
        return None

    def reset_sequence(self) -> None:
        """Forget the received counters (the next frame of each ID is accepted whatever its counter)."""
        for spec in self._by_name.values():
            spec.rx_last_counter = None
            spec.rx_candidate = None
