"""Encode and decode CAN frames through the DBC, with AUTOSAR E2E profile-2 protection.

The DBC (``dbc/ehs_hil.dbc``) is the single source of truth: frame IDs, layout, scaling, ranges,
cycle times (``GenMsgCycleTime``, a FLOAT in ms), the bitrate (network attribute ``Baudrate``) and
the E2E parameters (message attributes ``E2E_DataID`` and ``E2E_MaxDeltaCounter``) are read from
it. Python only knows the two E2E signal names, ``E2E_CRC`` (byte 0) and ``E2E_Counter`` (low
nibble of byte 1).

A :class:`Codec` belongs to one node. It keeps one alive counter per transmitted message and the
last accepted counter per received message, so a process uses one codec for its node.

Neither :meth:`Codec.encode` nor :meth:`Codec.decode` raises: a frame that cannot be encoded or
is not accepted gives ``None`` and is counted in :attr:`Codec.stats`.

The CRC is CRC-8 AUTOSAR exactly as :func:`cantools.autosar.end_to_end.compute_profile2_crc`
computes it with an int data ID (bytes 1..n, then the data ID). cantools computes it through
crccheck bit by bit, about 7.5 µs a frame here; this module uses a 256-entry table built from the
crccheck ``Crc8Autosar`` parameters and checks it against cantools at import, falling back to the
cantools functions if they ever disagree.

Likewise for the layout: ``Message.encode``/``decode`` spend most of their time on checks this
codec does itself (range, length). The codec packs and unpacks raw values with the bitstruct
formats that cantools compiles from the DBC signals
(``cantools.database.utils.create_encode_decode_formats``, the same call ``Message`` makes), and
checks each message's packing against ``Message.encode``/``decode`` when the codec is built,
falling back to them for a message where they disagree.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import pathlib
import time
from collections.abc import Mapping
from typing import Any

import can
import cantools
import cantools.database
from cantools.autosar.end_to_end import check_profile2_crc, compute_profile2_crc
from crccheck.crc import Crc8Autosar

try:  # a module-level helper of cantools, not a documented API: the codec works without it
    from cantools.database.utils import create_encode_decode_formats
except ImportError:  # pragma: no cover - only if cantools moves it
    create_encode_decode_formats = None

from hil.errors import HilError

__all__ = [
    "DEFAULT_DBC_PATH",
    "REJECTION_REASONS",
    "Codec",
    "CodecStats",
    "crc8_profile2",
    "load_database",
]

LOG = logging.getLogger(__name__)

DEFAULT_DBC_PATH: pathlib.Path = pathlib.Path(__file__).resolve().parents[2] / "dbc" / "ehs_hil.dbc"

CRC_SIGNAL = "E2E_CRC"
COUNTER_SIGNAL = "E2E_Counter"
DATA_ID_ATTRIBUTE = "E2E_DataID"
MAX_DELTA_ATTRIBUTE = "E2E_MaxDeltaCounter"
BITRATE_ATTRIBUTE = "Baudrate"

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
# CRC-8 AUTOSAR, table driven
# --------------------------------------------------------------------------------------------

def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC_POLY = Crc8Autosar._poly  # noqa: SLF001 - the parameters of the same CRC cantools uses
_CRC_INIT = Crc8Autosar._initvalue  # noqa: SLF001
_CRC_XOR_OUT = Crc8Autosar._xor_output  # noqa: SLF001
_CRC_TABLE = _crc8_table(_CRC_POLY)


def _crc8_fast(data: bytes | bytearray, data_id: int) -> int:
    """CRC-8 AUTOSAR over ``data[1:]`` followed by the data ID byte."""
    table = _CRC_TABLE
    crc = _CRC_INIT
    for byte in data[1:]:
        crc = table[crc ^ byte]
    crc = table[crc ^ data_id]
    return crc ^ _CRC_XOR_OUT


def _always(msg: object) -> bool:
    return True


def _crc8_cantools(data: bytes | bytearray, data_id: int) -> int:
    crc = compute_profile2_crc(bytes(data), data_id)
    if crc is None:  # payload shorter than 2 bytes
        raise ValueError("E2E profile 2 needs at least 2 bytes")
    return crc


def _fast_crc_agrees() -> bool:
    samples = [bytes(8), b"\xff" * 8, bytes(range(8)), b"\x00\x13\x37\xc0\xff\xee\x42\x99"]
    for data_id in (0, 1, 0x22, 0x7F, 0xFF):
        for payload in samples:
            if _crc8_fast(payload, data_id) != compute_profile2_crc(payload, data_id):
                return False
            good = bytes([_crc8_fast(payload, data_id)]) + payload[1:]
            if check_profile2_crc(good, data_id) is not True:
                return False
    return True


if _fast_crc_agrees():
    crc8_profile2 = _crc8_fast
else:  # pragma: no cover - only if crccheck/cantools change their CRC definition
    LOG.warning("table CRC-8 disagrees with cantools profile 2; using the cantools functions")
    crc8_profile2 = _crc8_cantools

crc8_profile2.__doc__ = (
    "E2E profile-2 CRC of a payload (byte 0 ignored) with an int data ID, as "
    "cantools.autosar.end_to_end.compute_profile2_crc computes it."
)


# --------------------------------------------------------------------------------------------
# Database loading
# --------------------------------------------------------------------------------------------

def load_database(path: str | pathlib.Path | None = None) -> cantools.database.can.Database:
    """Load the DBC (default :data:`DEFAULT_DBC_PATH`); :class:`HilError` if missing or invalid."""
    dbc_path = pathlib.Path(path) if path is not None else DEFAULT_DBC_PATH
    if not dbc_path.is_file():
        raise HilError(f"DBC file not found: {dbc_path}")
    try:
        db = cantools.database.load_file(str(dbc_path), database_format="dbc", strict=True)
    except Exception as exc:  # cantools raises several unrelated types on bad input
        raise HilError(f"cannot parse DBC file {dbc_path}: {exc}") from exc
    if not isinstance(db, cantools.database.can.Database):
        raise HilError(f"DBC file {dbc_path} is not a CAN database")
    return db


def _attribute(db: cantools.database.can.Database, owner: Any, name: str) -> Any:
    """Value of a DBC attribute on ``owner`` (message or database), else its definition default."""
    dbc = getattr(owner, "dbc", None)
    if dbc is not None and name in dbc.attributes:
        return dbc.attributes[name].value
    definitions = db.dbc.attribute_definitions if db.dbc is not None else {}
    definition = definitions.get(name)
    return None if definition is None else definition.default_value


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
# Per-message tables
# --------------------------------------------------------------------------------------------

class _MessageSpec:
    """Everything the hot paths need about one message, computed once."""

    __slots__ = (
        "message", "name", "frame_id", "length", "data_id", "max_delta", "own",
        "tx_signals", "tx_raw", "tx_counter", "rx_signals", "rx_last_counter", "rx_candidate",
        "cycle_time_s", "pack", "unpack",
    )

    def __init__(self, db: cantools.database.can.Database, message: Any, node: str) -> None:
        name = message.name
        self.message = message
        self.name = name
        self.frame_id = message.frame_id
        self.length = message.length
        self.own = node in message.senders

        if message.is_extended_frame:
            raise HilError(f"DBC message {name}: extended (29-bit) IDs are not supported")
        if message.is_fd or self.length > 8:
            raise HilError(f"DBC message {name}: only classic CAN frames (<= 8 bytes) are supported")
        if message.is_multiplexed() or message.is_container:
            raise HilError(f"DBC message {name}: multiplexed/container messages are not supported")

        try:
            crc_sig = message.get_signal_by_name(CRC_SIGNAL)
            ctr_sig = message.get_signal_by_name(COUNTER_SIGNAL)
        except KeyError:
            raise HilError(f"DBC message {name}: needs signals {CRC_SIGNAL} and {COUNTER_SIGNAL}") from None
        if (crc_sig.start, crc_sig.length, crc_sig.byte_order, crc_sig.is_signed) != (0, 8, "little_endian", False):
            raise HilError(f"DBC message {name}: {CRC_SIGNAL} must be unsigned 8 bits at bit 0")
        if (ctr_sig.start, ctr_sig.length, ctr_sig.byte_order, ctr_sig.is_signed) != (8, 4, "little_endian", False):
            raise HilError(f"DBC message {name}: {COUNTER_SIGNAL} must be unsigned 4 bits at bit 8")

        if message.dbc is None or DATA_ID_ATTRIBUTE not in message.dbc.attributes:
            raise HilError(f"DBC message {name}: attribute {DATA_ID_ATTRIBUTE} is not set")
        data_id = message.dbc.attributes[DATA_ID_ATTRIBUTE].value
        if not isinstance(data_id, int) or not 0 <= data_id <= 255:
            raise HilError(f"DBC message {name}: {DATA_ID_ATTRIBUTE} must be an integer 0..255")
        self.data_id = data_id

        max_delta = _attribute(db, message, MAX_DELTA_ATTRIBUTE)
        max_delta = 1 if max_delta is None else int(max_delta)
        if not 1 <= max_delta <= 14:
            raise HilError(f"DBC message {name}: {MAX_DELTA_ATTRIBUTE} must be 1..14")
        self.max_delta = max_delta

        if not message.cycle_time or message.cycle_time <= 0:
            raise HilError(f"DBC message {name}: GenMsgCycleTime is not set")
        self.cycle_time_s = float(message.cycle_time) / 1000.0

        tx: list[tuple[str, float, float, int, int]] = []
        rx: list[tuple[str, float, float, int, int, bool]] = []
        for sig in message.signals:
            if sig.conversion.is_float:
                raise HilError(f"DBC message {name}: float signal {sig.name} is not supported")
            scale = float(sig.conversion.scale)
            offset = float(sig.conversion.offset)
            lo_bits, hi_bits = _bit_limits(sig)
            # Raw limits of the DBC [min|max] range; a small tolerance absorbs float noise
            # (e.g. 1 / 2e-6 = 499999.99999999994).
            lo_raw, hi_raw = lo_bits, hi_bits
            if sig.minimum is not None:
                bound = (sig.minimum - offset) / scale
                if scale > 0:
                    lo_raw = max(lo_raw, math.ceil(bound - 1e-6))
                else:
                    hi_raw = min(hi_raw, math.floor(bound + 1e-6))
            if sig.maximum is not None:
                bound = (sig.maximum - offset) / scale
                if scale > 0:
                    hi_raw = min(hi_raw, math.floor(bound + 1e-6))
                else:
                    lo_raw = max(lo_raw, math.ceil(bound - 1e-6))
            if lo_raw > hi_raw:
                raise HilError(f"DBC message {name}: signal {sig.name} range is empty in raw values")
            identity = scale == 1.0 and offset == 0.0
            if sig.name not in (CRC_SIGNAL, COUNTER_SIGNAL):
                tx.append((sig.name, scale, offset, lo_raw, hi_raw))
            if sig.name != CRC_SIGNAL:
                rx.append((sig.name, scale, offset, lo_raw, hi_raw, identity))
        self.tx_signals = tuple(tx)
        self.rx_signals = tuple(rx)
        # Reused raw-value dict for encode (cantools does not keep it).
        self.tx_raw = {sig.name: 0 for sig in message.signals}
        self.tx_counter = 0
        self.rx_last_counter: int | None = None
        self.rx_candidate: int | None = None  # counter of the last frame rejected for a gap
        self.pack, self.unpack = _layout(message)


def _bit_limits(sig: Any) -> tuple[int, int]:
    """The smallest and largest raw value a signal's bits can hold."""
    if sig.is_signed:
        return -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    return 0, (1 << sig.length) - 1


def _layout(message: Any) -> tuple[Any, Any]:
    """``(pack, unpack)`` between raw signal values and the payload of ``message``.

    ``pack(raw) -> bytes`` and ``unpack(data) -> {signal: raw}`` do what ``message.encode(raw,
    scaling=False, padding=False, strict=False)`` and ``message.decode(data, decode_choices=False,
    scaling=False)`` do for a payload of the right length, with the bitstruct formats cantools
    compiles for the message, without the per-call checks. They are compared with those calls
    on raw patterns (every signal at its bit limits, zero, and mixed values); if anything
    differs, the cantools calls are returned instead.
    """
    def slow_pack(raw):
        return message.encode(raw, scaling=False, padding=False, strict=False)

    def slow_unpack(data):
        return message.decode(bytes(data), decode_choices=False, scaling=False)

    try:
        if create_encode_decode_formats is None:
            raise ValueError("cantools.database.utils.create_encode_decode_formats is missing")
        formats = create_encode_decode_formats(message.signals, message.length)
        big, little, length = formats.big_endian, formats.little_endian, message.length
        if any(sig.byte_order == "big_endian" for sig in message.signals):
            def pack(raw):
                return (int.from_bytes(big.pack(raw), "big")
                        | int.from_bytes(little.pack(raw), "little")).to_bytes(length, "big")

            def unpack(data):
                return {**big.unpack(data), **little.unpack(data[::-1])}
        else:  # the usual case: one format, the payload is its bytes reversed
            def pack(raw):
                return little.pack(raw)[::-1]

            def unpack(data):
                return little.unpack(data[::-1])

        limits = {sig.name: _bit_limits(sig) for sig in message.signals}
        patterns = [{n: lo for n, (lo, hi) in limits.items()}, {n: hi for n, (lo, hi) in limits.items()},
                    {n: 0 for n in limits},
                    {n: (lo if i % 2 else hi) for i, (n, (lo, hi)) in enumerate(limits.items())},
                    {n: (lo + hi) // 3 for n, (lo, hi) in limits.items()}]
        for raw in patterns:
            data = pack(raw)
            if data != slow_pack(raw) or unpack(bytearray(data)) != slow_unpack(data):
                raise ValueError("packing differs from cantools")
        return pack, unpack
    except Exception as exc:  # noqa: BLE001 - any surprise: use cantools' own calls
        LOG.warning("DBC message %s: fast packing unavailable (%s); using cantools encode/decode",
                    message.name, exc)
        return slow_pack, slow_unpack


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
