"""Serial framing: ``COBS(header | payload | CRC-32C) 0x00`` (firmware: ``core/proto.c``, frames).

:func:`encode_frame` builds a wire frame, :func:`decode_frame` checks one block, and
:class:`FrameDecoder` is the streaming receiver: it resynchronises on every 0x00, drops and counts
bad frames, and never raises.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from dataclasses import dataclass, field

from ecp_rt.protocol.cobs import cobs_decode, cobs_encode
from ecp_rt.protocol.crc import crc32c
from ecp_rt.protocol.errors import ProtocolError
from ecp_rt.protocol.messages import _BY_TYPE, MAX_PAYLOAD, Message

HEADER_LEN = 4
CRC_LEN = 4
MAX_RAW = HEADER_LEN + MAX_PAYLOAD + CRC_LEN  # 56
MAX_ENCODED = MAX_RAW + MAX_RAW // 254 + 1  # 57: COBS worst case
MAX_WIRE = MAX_ENCODED + 1  # with the 0x00 delimiter


@dataclass(frozen=True)
class Frame:
    """A decoded serial frame: header ``seq`` and the typed message."""

    seq: int
    message: Message


def encode_frame(message: Message, seq: int, *, leading_delimiter: bool = False) -> bytes:
    """Build the wire bytes of one frame: COBS(header | payload | CRC-32C) followed by 0x00.

    ``leading_delimiter`` prepends a 0x00, which makes the receiver drop whatever partial garbage
    preceded the frame (useful for the first frame of a session or after a line error).
    """
    payload = message.pack()
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(
            f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}", reason="oversize"
        )
    raw = struct.pack("<BBH", message.TYPE, 0, seq & 0xFFFF) + payload
    raw += struct.pack("<I", crc32c(raw))
    wire = cobs_encode(raw) + b"\x00"
    return b"\x00" + wire if leading_delimiter else wire


def decode_frame(block: bytes | bytearray) -> Frame:
    """Decode and validate one COBS block (the bytes between two 0x00, delimiters excluded).

    The checks and their order match the firmware: size, COBS, length, CRC-32C, reserved header
    byte, known type, exact payload length and reserved fields. Raises :class:`ProtocolError`.
    """
    if len(block) > MAX_ENCODED:
        raise ProtocolError(f"block of {len(block)} bytes exceeds {MAX_ENCODED}", reason="oversize")
    raw = cobs_decode(block)
    if len(raw) < HEADER_LEN + CRC_LEN:
        raise ProtocolError(
            f"frame of {len(raw)} bytes is shorter than header + CRC", reason="short"
        )
    if len(raw) > MAX_RAW:
        raise ProtocolError(f"frame of {len(raw)} bytes exceeds {MAX_RAW}", reason="oversize")
    body, (crc,) = raw[:-CRC_LEN], struct.unpack("<I", raw[-CRC_LEN:])
    if crc32c(body) != crc:
        raise ProtocolError("CRC-32C mismatch", reason="crc")
    mtype, rsv, seq = struct.unpack("<BBH", body[:HEADER_LEN])
    if rsv:
        raise ProtocolError("reserved header byte not zero", reason="header")
    cls = _BY_TYPE.get(mtype)
    if cls is None:
        raise ProtocolError(f"unknown message type 0x{mtype:02x}", reason="type")
    return Frame(seq, cls.unpack(bytes(body[HEADER_LEN:])))


# : Reasons for rejecting a frame whose CRC matched: not line noise, but a sender speaking another
# protocol.
CRC_VALID_REJECTS = ("header", "type", "length")


@dataclass
class DecoderStats:
    """Counters of a :class:`FrameDecoder`: good frames, bad ones by reason, empty blocks."""

    frames: int = 0
    bad: int = 0
    empty: int = 0
    by_reason: dict[str, int] = field(default_factory=dict)


class FrameDecoder:
    """Streaming receiver for the serial link.

    ``feed(data)`` accepts any chunking of the byte stream and returns the frames completed by it.
    Blocks are split on 0x00; an invalid block is dropped and counted in :attr:`stats` (never
    raised), a block growing past :data:`MAX_ENCODED` bytes is discarded up to the next 0x00.
    """

    def __init__(self) -> None:
        self.stats = DecoderStats()
        self._buf = bytearray()
        self._overflow = False

    def reset(self) -> None:
        """Drop any partial block (the counters are kept)."""
        self._buf.clear()
        self._overflow = False

    def _bad(self, reason: str) -> None:
        self.stats.bad += 1
        self.stats.by_reason[reason] = self.stats.by_reason.get(reason, 0) + 1

    def _append(self, piece: bytes) -> None:
        if self._overflow or not piece:
            return
        if len(self._buf) + len(piece) > MAX_ENCODED:
            self._overflow = True
            self._buf.clear()
        else:
            self._buf += piece

    def _end_block(self, out: list[Frame]) -> None:
        if self._overflow:
            self._bad("oversize")
        elif not self._buf:
            self.stats.empty += 1
        else:
            try:
                out.append(decode_frame(bytes(self._buf)))
                self.stats.frames += 1
            except ProtocolError as exc:
                self._bad(exc.reason)
        self.reset()

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """The frames completed by ``data`` (any chunking); bad blocks are counted, never raised."""
        data = bytes(data)
        out: list[Frame] = []
        start = 0
        while True:
            idx = data.find(0, start)
            if idx < 0:
                self._append(data[start:])
                return out
            self._append(data[start:idx])
            self._end_block(out)
            start = idx + 1


def iter_frames(chunks: Iterable[bytes]) -> Iterable[Frame]:
    """Convenience: decode an iterable of byte chunks with one :class:`FrameDecoder`."""
    dec = FrameDecoder()
    for chunk in chunks:
        yield from dec.feed(chunk)
