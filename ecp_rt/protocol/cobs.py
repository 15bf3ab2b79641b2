"""COBS byte stuffing (Cheshire & Baker 1999) of the serial frames (firmware: ``core/cobs.c``)."""

from __future__ import annotations

from ecp_rt.protocol.errors import ProtocolError

__all__ = ["cobs_decode", "cobs_encode"]


def cobs_encode(data: bytes | bytearray) -> bytes:
    """COBS-encode ``data`` (no delimiter added); the result contains no 0x00 byte.

    Byte-exact with the firmware's encoder: a run of 254 non-zero bytes is a 0xFF block, with no
    trailing code byte when the input ends right after it.
    """
    out = bytearray(b"\x00")
    code_pos = 0
    code = 1
    n = len(data)
    for i, b in enumerate(data):
        if b == 0:
            out[code_pos] = code
            code = 1
            code_pos = len(out)
            out.append(0)
        else:
            out.append(b)
            code += 1
            if code == 0xFF:
                out[code_pos] = code
                code = 1
                if i + 1 == n:
                    return bytes(out)
                code_pos = len(out)
                out.append(0)
    out[code_pos] = code
    return bytes(out)


def cobs_decode(block: bytes | bytearray) -> bytes:
    """Decode one COBS block (without its delimiter). Raises :class:`ProtocolError` (reason
    ``"cobs"``)."""
    n = len(block)
    if n == 0:
        raise ProtocolError("empty COBS block", reason="cobs")
    out = bytearray()
    i = 0
    while i < n:
        code = block[i]
        i += 1
        if code == 0:
            raise ProtocolError("0x00 inside a COBS block", reason="cobs")
        end = i + code - 1
        if end > n:
            raise ProtocolError("COBS code points past the end of the block", reason="cobs")
        chunk = block[i:end]
        if 0 in chunk:
            raise ProtocolError("0x00 inside a COBS block", reason="cobs")
        out += chunk
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)
