"""The AUTOSAR E2E profile-2 CRC of the project's frames.

The CRC is CRC-8 AUTOSAR exactly as :func:`cantools.autosar.end_to_end.compute_profile2_crc`
computes it with an int data ID (bytes 1..n, then the data ID). cantools computes it through
crccheck bit by bit; this module uses a 256-entry table built from the crccheck ``Crc8Autosar``
parameters and checks it against cantools at import, falling back to the cantools functions if
they ever disagree. The same routine in C is firmware_sim/c/e2e_profile2.c.
"""

from __future__ import annotations

import logging

from cantools.autosar.end_to_end import check_profile2_crc, compute_profile2_crc
from crccheck.crc import Crc8Autosar

__all__ = ["crc8_profile2"]

LOG = logging.getLogger(__name__)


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
