"""The CAN mapping: classic 8-byte frames at 1 Mbit/s, signals as in ``firmware_bridge/ecp210.dbc``
(firmware: ``core/proto_can.c``).

:func:`can_encode` and :func:`can_decode` for single frames, :class:`CanTelemetryPairer` to join the
two telemetry frames of one sample, :func:`config_pages` and :class:`InfoAssembler` for the
multiplexed CONFIG and INFO frames.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, ClassVar, Union, get_args

from ecp_rt.protocol.errors import ProtocolError
from ecp_rt.protocol.messages import PROTO_MAJOR, PROTO_MINOR, Config, HelloReply


class CanId(IntEnum):
    """11-bit identifiers (lower = higher priority), see ``firmware_bridge/ecp210.dbc``."""

    ESTOP = 0x010
    FAULT = 0x020
    FORCE_CMD = 0x100
    TELEM_A = 0x180
    TELEM_B = 0x181
    CONTROL = 0x200
    ACK = 0x280
    CONFIG = 0x300
    INFO = 0x380


class CanOp(IntEnum):
    """CONTROL frame operations."""

    HELLO = 1
    CLEAR_FAULT = 2
    ZERO = 3


class CanConfigPage(IntEnum):
    """CONFIG frame pages; COMMIT applies the staged pages."""

    COMMIT = 0
    WATCHDOG_US = 1
    FORCE_LIMIT_MN = 2
    TRAVEL_MIN1 = 3
    TRAVEL_MAX1 = 4
    TRAVEL_MIN2 = 5
    TRAVEL_MAX2 = 6
    FLAGS = 7
    ENC_JUMP_MAX = 8


class CanInfoPage(IntEnum):
    """INFO frame pages (the CAN HELLO reply)."""

    VERSIONS = 0
    BOARD = 1
    SAMPLE_PERIOD_US = 2
    COUNTS_PER_M1 = 3
    COUNTS_PER_M2 = 4
    FORCE_LIMIT_MAX_MN = 5
    FORCE_LIMIT_MN = 6
    DAC_FULL_SCALE_MN = 7
    WATCHDOG_MIN_US = 8
    WATCHDOG_MAX_US = 9
    WATCHDOG_US = 10


_ENC24 = 8388607


def _sat(v: int, lim: int) -> int:
    return max(-lim, min(lim, v))


def _i24(b: bytes) -> int:
    v = b[0] | b[1] << 8 | b[2] << 16
    return v - (1 << 24) if v & 0x800000 else v


def _u24le(v: int) -> bytes:
    v &= 0xFFFFFF
    return bytes((v & 0xFF, v >> 8 & 0xFF, v >> 16))


def _need(data: bytes, dlc: int, name: str) -> None:
    if len(data) != dlc:
        raise ProtocolError(f"{name}: DLC {len(data)}, expected {dlc}", reason="length")


@dataclass(frozen=True)
class CanEstop:
    """ESTOP (host -> board); the board honours any DLC."""

    reason: int = 0
    ID: ClassVar[int] = CanId.ESTOP

    def pack(self) -> bytes:
        return bytes((self.reason & 0xFF,))

    @classmethod
    def unpack(cls, data: bytes) -> CanEstop:
        return cls(data[0] if data else 0)


@dataclass(frozen=True)
class CanFault:
    """FAULT (board -> host): all latched faults, the new ones, low byte of the sample number."""

    faults: int
    new_faults: int
    sample: int
    ID: ClassVar[int] = CanId.FAULT

    def pack(self) -> bytes:
        return struct.pack("<HHB", self.faults, self.new_faults, self.sample & 0xFF)

    @classmethod
    def unpack(cls, data: bytes) -> CanFault:
        _need(data, 5, "FAULT")
        return cls(*struct.unpack("<HHB", data))


@dataclass(frozen=True)
class CanForceCommand:
    """FORCE_CMD (host -> board): int16 mN (saturated), 8-bit seq and answered sample, enable."""

    force_mn: int
    seq: int
    answers: int = 0
    enable: bool = True
    ID: ClassVar[int] = CanId.FORCE_CMD

    def pack(self) -> bytes:
        return struct.pack(
            "<hBBB",
            _sat(self.force_mn, 32767),
            self.seq & 0xFF,
            self.answers & 0xFF,
            1 if self.enable else 0,
        )

    @classmethod
    def unpack(cls, data: bytes) -> CanForceCommand:
        _need(data, 5, "FORCE_CMD")
        f, seq, ans, flags = struct.unpack("<hBBB", data)
        if flags & ~1:
            raise ProtocolError("FORCE_CMD undefined flag bits set", reason="length")
        return cls(f, seq, ans, bool(flags & 1))


@dataclass(frozen=True)
class CanTelemetryA:
    """TELEM_A (board -> host): int24 counts of both carts, last command seq, sample seq."""

    enc1: int
    enc2: int
    cmd_seq: int
    seq: int
    ID: ClassVar[int] = CanId.TELEM_A

    def pack(self) -> bytes:
        return (
            _u24le(_sat(self.enc1, _ENC24))
            + _u24le(_sat(self.enc2, _ENC24))
            + bytes((self.cmd_seq & 0xFF, self.seq & 0xFF))
        )

    @classmethod
    def unpack(cls, data: bytes) -> CanTelemetryA:
        _need(data, 8, "TELEM_A")
        return cls(_i24(data[0:3]), _i24(data[3:6]), data[6], data[7])


@dataclass(frozen=True)
class CanTelemetryB:
    """TELEM_B (board -> host): 24-bit board time, status and fault low bytes, int16 mN, sample
    seq."""

    time_us24: int
    status: int
    faults: int
    force_mn: int
    seq: int
    ID: ClassVar[int] = CanId.TELEM_B

    def pack(self) -> bytes:
        return _u24le(self.time_us24) + struct.pack(
            "<BBhB",
            self.status & 0xFF,
            self.faults & 0xFF,
            _sat(self.force_mn, 32767),
            self.seq & 0xFF,
        )

    @classmethod
    def unpack(cls, data: bytes) -> CanTelemetryB:
        _need(data, 8, "TELEM_B")
        t = data[0] | data[1] << 8 | data[2] << 16
        st, fl, f, seq = struct.unpack("<BBhB", data[3:8])
        return cls(t, st, fl, f, seq)


@dataclass(frozen=True)
class CanControl:
    """CONTROL (host -> board): ``op`` HELLO (arg = major | minor << 8), CLEAR_FAULT (arg = mask),
    ZERO (arg = mask)."""

    op: int
    seq: int
    arg: int = 0
    ID: ClassVar[int] = CanId.CONTROL

    @classmethod
    def hello(cls, seq: int, major: int = PROTO_MAJOR, minor: int = PROTO_MINOR) -> CanControl:
        """CONTROL(HELLO): open a session for protocol ``major.minor``."""
        return cls(CanOp.HELLO, seq, major | minor << 8)

    @classmethod
    def clear_fault(cls, seq: int, mask: int = 0xFFFF) -> CanControl:
        """CONTROL(CLEAR_FAULT): clear the latched faults in ``mask`` whose cause is gone."""
        return cls(CanOp.CLEAR_FAULT, seq, mask)

    @classmethod
    def zero(cls, seq: int, mask: int = 3) -> CanControl:
        """CONTROL(ZERO): zero the encoders in ``mask`` (bit 0 cart 1, bit 1 cart 2)."""
        return cls(CanOp.ZERO, seq, mask)

    def pack(self) -> bytes:
        return struct.pack("<BBH", self.op, self.seq & 0xFF, self.arg & 0xFFFF)

    @classmethod
    def unpack(cls, data: bytes) -> CanControl:
        _need(data, 4, "CONTROL")
        op, seq, arg = struct.unpack("<BBH", data)
        if op not in tuple(CanOp) or (op == CanOp.ZERO and arg & ~3):
            raise ProtocolError(f"CONTROL op {op} / arg {arg:#x} invalid", reason="length")
        return cls(op, seq, arg)


@dataclass(frozen=True)
class CanAck:
    """ACK (board -> host): ``kind`` is the serial MsgType of the request, ``code`` an AckCode,
    ``ref`` its seq or page."""

    kind: int
    code: int
    ref: int
    ID: ClassVar[int] = CanId.ACK

    def pack(self) -> bytes:
        return bytes((self.kind & 0xFF, self.code & 0xFF, self.ref & 0xFF))

    @classmethod
    def unpack(cls, data: bytes) -> CanAck:
        _need(data, 3, "ACK")
        return cls(data[0], data[1], data[2])


@dataclass(frozen=True)
class CanConfig:
    """CONFIG (host -> board): one staged page, ``value`` as 32 bits (signed pages are two's
    complement)."""

    page: int
    value: int
    ID: ClassVar[int] = CanId.CONFIG

    def pack(self) -> bytes:
        return struct.pack("<BI", self.page, self.value & 0xFFFFFFFF)

    @classmethod
    def unpack(cls, data: bytes) -> CanConfig:
        _need(data, 5, "CONFIG")
        page, value = struct.unpack("<BI", data)
        if page > CanConfigPage.ENC_JUMP_MAX:
            raise ProtocolError(f"CONFIG page {page} unknown", reason="length")
        if not config_value_fits(page, value):
            raise ProtocolError(
                f"CONFIG page {CanConfigPage(page).name}: value {value:#x} does not fit the field",
                reason="length",
            )
        return cls(page, value)


def config_value_fits(page: int, value: int) -> bool:
    """Whether ``value`` fits CAN CONFIG page ``page`` without truncation or undefined bits (COMMIT:
    0)."""
    P = CanConfigPage
    if page == P.COMMIT:
        return value == 0
    if page == P.FLAGS:
        return value & ~1 == 0
    if page == P.ENC_JUMP_MAX:
        return 0 <= value <= 0xFFFF
    return page in tuple(P) and 0 <= value <= 0xFFFFFFFF


@dataclass(frozen=True)
class CanInfo:
    """INFO (board -> host): one page of the HELLO reply; ``raw`` is the 4 value bytes."""

    page: int
    raw: bytes
    ID: ClassVar[int] = CanId.INFO

    def pack(self) -> bytes:
        return bytes((self.page,)) + self.raw

    @classmethod
    def unpack(cls, data: bytes) -> CanInfo:
        _need(data, 5, "INFO")
        if data[0] > CanInfoPage.WATCHDOG_US:
            raise ProtocolError(f"INFO page {data[0]} unknown", reason="length")
        return cls(data[0], bytes(data[1:5]))


CanMessage = Union[  # noqa: UP007 - a runtime alias: Python 3.11 cannot `|` the classes here
    CanEstop,
    CanFault,
    CanForceCommand,
    CanTelemetryA,
    CanTelemetryB,
    CanControl,
    CanAck,
    CanConfig,
    CanInfo,
]
_CAN_BY_ID: dict[int, Any] = {cls.ID: cls for cls in get_args(CanMessage)}


def can_encode(msg: CanMessage) -> tuple[int, bytes]:
    """(arbitration id, data) of a CAN message, as in the DBC."""
    return int(msg.ID), msg.pack()


def can_decode(arbitration_id: int, data: bytes | bytearray) -> CanMessage:
    """Typed message of a received frame. Raises :class:`ProtocolError` for foreign IDs (reason
    ``"type"``) or bad content."""
    cls = _CAN_BY_ID.get(arbitration_id)
    if cls is None:
        raise ProtocolError(
            f"CAN id 0x{arbitration_id:03x} is not part of the protocol", reason="type"
        )
    msg: CanMessage = cls.unpack(bytes(data))
    return msg


def config_pages(cfg: Config) -> list[CanConfig]:
    """The CONFIG frames that set ``cfg`` over CAN, COMMIT last (send them one at a time, waiting
    for each ACK)."""
    P = CanConfigPage
    vals = [
        (P.WATCHDOG_US, cfg.watchdog_us),
        (P.FORCE_LIMIT_MN, cfg.force_limit_mn),
        (P.TRAVEL_MIN1, cfg.travel_min[0]),
        (P.TRAVEL_MAX1, cfg.travel_max[0]),
        (P.TRAVEL_MIN2, cfg.travel_min[1]),
        (P.TRAVEL_MAX2, cfg.travel_max[1]),
        (P.FLAGS, 1 if cfg.travel_limits else 0),
        (P.ENC_JUMP_MAX, cfg.enc_jump_max),
    ]
    return [CanConfig(int(p), v & 0xFFFFFFFF) for p, v in vals] + [CanConfig(int(P.COMMIT), 0)]


def info_pages(reply: HelloReply) -> list[CanInfo]:
    """The INFO frames of a HELLO reply (what the board sends over CAN), pages 0..10."""
    P = CanInfoPage
    u32, i32, f32 = (
        (lambda v: struct.pack("<I", v)),
        (lambda v: struct.pack("<i", v)),
        (lambda v: struct.pack("<f", v)),
    )
    return [
        CanInfo(
            P.VERSIONS,
            bytes((reply.proto_major, reply.proto_minor, reply.fw_version[0], reply.fw_version[1])),
        ),
        CanInfo(
            P.BOARD, bytes((reply.fw_version[2], reply.dac_bits)) + struct.pack("<H", reply.caps)
        ),
        CanInfo(P.SAMPLE_PERIOD_US, u32(reply.sample_period_us)),
        CanInfo(P.COUNTS_PER_M1, f32(reply.counts_per_m[0])),
        CanInfo(P.COUNTS_PER_M2, f32(reply.counts_per_m[1])),
        CanInfo(P.FORCE_LIMIT_MAX_MN, i32(reply.force_limit_max_mn)),
        CanInfo(P.FORCE_LIMIT_MN, i32(reply.force_limit_mn)),
        CanInfo(P.DAC_FULL_SCALE_MN, i32(reply.dac_full_scale_mn)),
        CanInfo(P.WATCHDOG_MIN_US, u32(reply.watchdog_min_us)),
        CanInfo(P.WATCHDOG_MAX_US, u32(reply.watchdog_max_us)),
        CanInfo(P.WATCHDOG_US, u32(reply.watchdog_us)),
    ]


class InfoAssembler:
    """Collects INFO pages; :meth:`feed` returns the :class:`HelloReply` once all 11 pages
    arrived."""

    def __init__(self) -> None:
        self._pages: dict[int, bytes] = {}

    def feed(self, info: CanInfo) -> HelloReply | None:
        """Take one INFO page; the whole reply once its 11 pages are in (a page 0 starts anew)."""
        if info.page == CanInfoPage.VERSIONS:
            self._pages.clear()
        self._pages[info.page] = info.raw
        if len(self._pages) < len(CanInfoPage):
            return None
        p = self._pages
        P = CanInfoPage

        def u32(k: int) -> int:
            return int(struct.unpack("<I", p[k])[0])

        def i32(k: int) -> int:
            return int(struct.unpack("<i", p[k])[0])

        def f32(k: int) -> float:
            return float(struct.unpack("<f", p[k])[0])

        v, b = p[P.VERSIONS], p[P.BOARD]
        return HelloReply(
            v[0],
            v[1],
            (v[2], v[3], b[0]),
            b[1],
            struct.unpack("<H", b[2:4])[0],
            u32(P.SAMPLE_PERIOD_US),
            (f32(P.COUNTS_PER_M1), f32(P.COUNTS_PER_M2)),
            i32(P.FORCE_LIMIT_MAX_MN),
            i32(P.FORCE_LIMIT_MN),
            i32(P.DAC_FULL_SCALE_MN),
            u32(P.WATCHDOG_MIN_US),
            u32(P.WATCHDOG_MAX_US),
            u32(P.WATCHDOG_US),
        )


@dataclass(frozen=True)
class CanSample:
    """One board sample over CAN: TELEM_A and TELEM_B with the same seq, joined."""

    seq: int
    enc: tuple[int, int]
    cmd_seq: int
    time_us24: int
    status: int
    faults: int
    force_mn: int


class CanTelemetryPairer:
    """Joins TELEM_A and TELEM_B of the same sample (the board sends A then B).

    A frame whose partner never arrives is dropped and counted in :attr:`unpaired`.
    """

    def __init__(self) -> None:
        self._a: CanTelemetryA | None = None
        self.unpaired = 0

    def feed(self, msg: CanTelemetryA | CanTelemetryB) -> CanSample | None:
        """Take one telemetry frame; the joined sample when it completes a pair, else None."""
        if isinstance(msg, CanTelemetryA):
            if self._a is not None:
                self.unpaired += 1
            self._a = msg
            return None
        a, self._a = self._a, None
        if a is None or a.seq != msg.seq:
            self.unpaired += 1 + (a is not None)
            return None
        return CanSample(
            msg.seq,
            (a.enc1, a.enc2),
            a.cmd_seq,
            msg.time_us24,
            msg.status,
            msg.faults,
            msg.force_mn,
        )
