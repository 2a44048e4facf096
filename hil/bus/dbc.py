"""The DBC: loading it, and what the codec's hot paths need of each message, computed once.

The DBC (``dbc/ehs_hil.dbc``, shipped as package data) is the single source of truth: frame IDs,
layout, scaling, ranges, cycle times (``GenMsgCycleTime``, a FLOAT in ms), the bitrate (network
attribute ``Baudrate``) and the E2E parameters (message attributes ``E2E_DataID`` and
``E2E_MaxDeltaCounter``). Python only knows the two E2E signal names, ``E2E_CRC`` (byte 0) and
``E2E_Counter`` (low nibble of byte 1).

The layout: ``Message.encode``/``decode`` spend most of their time on checks the codec does
itself (range, length). The codec packs and unpacks raw values with the bitstruct formats that
cantools compiles from the DBC signals (``cantools.database.utils.create_encode_decode_formats``,
the same call ``Message`` makes), and :func:`_layout` checks each message's packing against
``Message.encode``/``decode``, falling back to them for a message where they disagree.
"""

from __future__ import annotations

import logging
import math
import pathlib
from typing import Any

import cantools
import cantools.database

try:  # a module-level helper of cantools, not a documented API: the codec works without it
    from cantools.database.utils import create_encode_decode_formats
except ImportError:  # pragma: no cover - only if cantools moves it
    create_encode_decode_formats = None

from hil.errors import HilError

LOG = logging.getLogger(__name__)

#: the shipped catalogue: package data (hil/dbc is the repository's dbc/ directory)
DEFAULT_DBC_PATH: pathlib.Path = pathlib.Path(__file__).resolve().parent.parent / "dbc" / "ehs_hil.dbc"

CRC_SIGNAL = "E2E_CRC"
COUNTER_SIGNAL = "E2E_Counter"
DATA_ID_ATTRIBUTE = "E2E_DataID"
MAX_DELTA_ATTRIBUTE = "E2E_MaxDeltaCounter"
BITRATE_ATTRIBUTE = "Baudrate"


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
