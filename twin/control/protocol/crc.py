"""CRC-16/MODBUS (poly 0x8005 reflected = 0xA001, init 0xFFFF, no final xor), table driven.

Check value: ``crc16_modbus(b"123456789") == 0x4B37``. On the wire the CRC goes low byte first,
as in Modbus RTU.
"""

from __future__ import annotations


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_TABLE = _make_table()


def crc16_modbus(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/MODBUS of ``data``; pass a previous result as ``crc`` to continue over more bytes."""
    table = _TABLE
    for byte in bytes(data):
        crc = (crc >> 8) ^ table[(crc ^ byte) & 0xFF]
    return crc
