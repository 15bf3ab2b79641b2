"""CRC-32C (Castagnoli), the serial frames' checksum (firmware: ``core/crc.c``)."""

from __future__ import annotations

__all__ = ["CRC32C_CHECK", "crc32c"]

CRC32C_CHECK = 0xE3069283  # crc32c(b"123456789")


def _crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc32c(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-32C (Castagnoli, reflected, init and xorout 0xFFFFFFFF) of ``data``.

    Pass a previous result as ``crc`` to continue a computation over split data:
    ``crc32c(b, crc32c(a)) == crc32c(a + b)``.
    """
    c = crc ^ 0xFFFFFFFF
    table = _CRC_TABLE
    for b in bytes(data):
        c = table[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF
