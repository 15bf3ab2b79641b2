"""Host side of the ECP-210 interface-board wire protocol, version 2.0 (spec: ``docs/protocol.md``).

Pure Python (``struct`` only), no I/O: the serial and CAN backends move the bytes, this module
turns them into typed messages and back. It is the same protocol as the board firmware's core
(``firmware_bridge/core``), and ``tests/test_fwcore.py`` cross-checks the two byte for byte.

Serial link
    ``wire = COBS(header | payload | crc32c) 0x00`` with ``header = type u8 | 0 u8 | seq u16``,
    little-endian, CRC-32C (Castagnoli; check value ``0xE3069283``) over header and payload.
    :func:`encode_frame` builds a wire frame, :func:`decode_frame` checks one block, and
    :class:`FrameDecoder` is the streaming receiver: it resynchronises on every 0x00, drops and
    counts bad frames, and never raises.

CAN link
    Classic frames at 1 Mbit/s, signals as in ``firmware_bridge/ecp210.dbc``: :func:`can_encode`
    and :func:`can_decode` for single frames, :class:`CanTelemetryPairer` to join the two
    telemetry frames of one sample, :func:`config_pages` and :class:`InfoAssembler` for the
    multiplexed CONFIG and INFO frames.

Units on the wire are integers: force in millinewtons, positions in encoder counts, time in
microseconds. :meth:`ForceCommand.from_newtons` is the one place where a float force in N becomes
a wire value, and it refuses NaN and infinities.

Errors: every malformed input raises :class:`ProtocolError` (a ``ValueError``), whose ``reason``
names the check that failed; :class:`FrameDecoder` counts these instead of raising.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag
from typing import Any, ClassVar, Iterable, Union

from ecp_rt.errors import EcpRtError

__all__ = [
    "PROTO_MAJOR", "PROTO_MINOR", "CRC32C_CHECK", "ProtocolError",
    "crc32c", "cobs_encode", "cobs_decode",
    "MsgType", "Status", "Fault", "Input", "Caps", "AckCode", "DISABLING_FAULTS", "WARNING_FAULTS",
    "STATUS_KNOWN", "FAULT_KNOWN", "INPUT_KNOWN", "CAPS_KNOWN", "undefined_bits",
    "Hello", "ForceCommand", "Config", "ClearFault", "Estop", "Zero",
    "HelloReply", "Telemetry", "FaultReport", "Ack", "Nack", "Message",
    "Frame", "encode_frame", "decode_frame", "FrameDecoder", "DecoderStats",
    "CanId", "CanOp", "CanConfigPage", "CanInfoPage",
    "CanEstop", "CanFault", "CanForceCommand", "CanTelemetryA", "CanTelemetryB", "CanControl",
    "CanAck", "CanConfig", "CanInfo", "CanMessage", "CanSample",
    "can_encode", "can_decode", "config_pages", "info_pages", "CanTelemetryPairer", "InfoAssembler",
    "CRC_VALID_REJECTS", "HEADER_LEN", "CRC_LEN", "MAX_PAYLOAD", "MAX_RAW", "MAX_ENCODED", "MAX_WIRE", "iter_frames",
]

PROTO_MAJOR = 2
PROTO_MINOR = 0

HEADER_LEN = 4
CRC_LEN = 4
MAX_PAYLOAD = 48
MAX_RAW = HEADER_LEN + MAX_PAYLOAD + CRC_LEN  # 56
MAX_ENCODED = MAX_RAW + MAX_RAW // 254 + 1  # 57: COBS worst case
MAX_WIRE = MAX_ENCODED + 1  # with the 0x00 delimiter

CRC32C_CHECK = 0xE3069283  # crc32c(b"123456789")

#: Bounds of a board's facts (HELLO_REPLY), the same as the firmware's own check at init.
MAX_SAMPLE_PERIOD_US = 100_000
MAX_COUNTS_PER_M = 1e9
MAX_DAC_FULL_SCALE_MN = 1_000_000
MAX_WATCHDOG_US = 10_000_000


class ProtocolError(EcpRtError, ValueError):
    """A frame, payload or CAN message that violates the protocol.

    ``reason`` is one of ``"cobs"``, ``"short"``, ``"oversize"``, ``"crc"``, ``"header"``,
    ``"type"``, ``"length"`` (wrong length or reserved bits set) or ``"value"`` (a field cannot be
    represented), matching the firmware's reject counters.
    """

    def __init__(self, message: str, *, reason: str = "value") -> None:
        super().__init__(message)
        self.reason = reason


# ---- CRC-32C ------------------------------------------------------------------------------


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


# ---- COBS ---------------------------------------------------------------------------------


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
    """Decode one COBS block (without its delimiter). Raises :class:`ProtocolError` (reason ``"cobs"``)."""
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


# ---- message set --------------------------------------------------------------------------


class MsgType(IntEnum):
    """Serial message types: host -> board below 0x80, board -> host from 0x80."""

    HELLO = 0x01
    FORCE_COMMAND = 0x02
    CONFIG = 0x03
    CLEAR_FAULT = 0x04
    ESTOP = 0x05
    ZERO = 0x06
    HELLO_REPLY = 0x81
    TELEMETRY = 0x82
    FAULT = 0x83
    ACK = 0x84
    NACK = 0x85


class Status(IntFlag):
    """Telemetry ``status``: the state in this sample (not latched)."""

    ENABLED = 1 << 0
    SESSION = 1 << 1
    CLAMPED = 1 << 2
    LIMIT_BLOCK = 1 << 3
    AT_SWITCH = 1 << 4
    PAST_TRAVEL = 1 << 5
    ENABLE_REFUSED = 1 << 6
    FAULT = 1 << 7  # a disabling fault is latched: the amplifier is held off
    CONFIGURED = 1 << 8
    WARNING = 1 << 9  # a warning bit is latched (LIMIT_HIT, TRAVEL_HIT, TICK_LATE)


class Fault(IntFlag):
    """Latched fault bits: cleared by CLEAR_FAULT once their cause is gone."""

    WATCHDOG = 1 << 0
    ESTOP = 1 << 1
    ENC_JUMP = 1 << 2
    AMP_FAULT = 1 << 3
    LSW_WIRING = 1 << 4
    LIMIT_HIT = 1 << 5  # warning
    TRAVEL_HIT = 1 << 6  # warning
    TICK_LATE = 1 << 7  # warning
    ENC_RANGE = 1 << 8


#: Faults that disable the amplifier and refuse enable until cleared; the others are warnings.
DISABLING_FAULTS = Fault.WATCHDOG | Fault.ESTOP | Fault.ENC_JUMP | Fault.AMP_FAULT | Fault.LSW_WIRING | Fault.ENC_RANGE
WARNING_FAULTS = Fault.LIMIT_HIT | Fault.TRAVEL_HIT | Fault.TICK_LATE


class Input(IntFlag):
    """Board inputs reported in telemetry (1 = active)."""

    LSW1_NEG = 1 << 0
    LSW1_POS = 1 << 1
    LSW2_NEG = 1 << 2
    LSW2_POS = 1 << 3
    AMP_FAULT = 1 << 4
    ESTOP = 1 << 5


class Caps(IntFlag):
    """HELLO_REPLY capability bits."""

    SERIAL = 1 << 0
    CAN = 1 << 1
    LIMIT_SWITCHES = 1 << 2
    AMP_FAULT_IN = 1 << 3
    ESTOP_IN = 1 << 4


#: The bits this protocol version defines in each flag word; any other bit is undefined (docs/protocol.md 1).
STATUS_KNOWN = int(sum(Status))
FAULT_KNOWN = int(sum(Fault))
INPUT_KNOWN = int(sum(Input))
CAPS_KNOWN = int(sum(Caps))


class AckCode(IntEnum):
    """ACK (OK) and NACK reason codes."""

    OK = 0
    BAD_VALUE = 1
    BUSY = 2
    VERSION = 3
    STILL_ACTIVE = 4
    UNKNOWN_TYPE = 5
    MALFORMED = 6


def _check_range(name: str, value: int, lo: int, hi: int) -> None:
    if not isinstance(value, int):
        raise ProtocolError(f"{name} must be an int, got {type(value).__name__}")
    if not lo <= value <= hi:
        raise ProtocolError(f"{name} = {value} out of range [{lo}, {hi}]")


def _length(payload: bytes, want: int, what: str) -> None:
    if len(payload) != want:
        raise ProtocolError(f"{what} payload is {len(payload)} bytes, expected {want}", reason="length")


@dataclass(frozen=True)
class Hello:
    """HELLO (host -> board): opens a session, disables the amplifier; answered by HELLO_REPLY."""

    proto_major: int = PROTO_MAJOR
    proto_minor: int = PROTO_MINOR
    TYPE: ClassVar[int] = MsgType.HELLO
    FMT: ClassVar[struct.Struct] = struct.Struct("<BBH")

    def pack(self) -> bytes:
        return self.FMT.pack(self.proto_major, self.proto_minor, 0)

    @classmethod
    def unpack(cls, payload: bytes) -> Hello:
        _length(payload, cls.FMT.size, "HELLO")
        major, minor, rsv = cls.FMT.unpack(payload)
        if rsv:
            raise ProtocolError("HELLO reserved field not zero", reason="length")
        return cls(major, minor)


@dataclass(frozen=True)
class ForceCommand:
    """FORCE_COMMAND (host -> board), one per sample.

    ``force_mn``: setpoint in millinewtons (int32), positive pushes cart 1 toward increasing
    counts; ``answers``: seq of the TELEMETRY sample it was computed from; ``enable``: request
    the amplifier on (off when False). The frame's header seq must change from one command to the
    next: a repeated seq is ignored by the board and does not feed its watchdog.
    """

    force_mn: int
    answers: int = 0
    enable: bool = True
    TYPE: ClassVar[int] = MsgType.FORCE_COMMAND
    FMT: ClassVar[struct.Struct] = struct.Struct("<iHBB")

    @classmethod
    def from_newtons(cls, force_n: float, answers: int = 0, enable: bool = True) -> ForceCommand:
        """Round a force in N to the wire's mN. NaN and infinities raise :class:`ProtocolError`."""
        if not math.isfinite(force_n):
            raise ProtocolError(f"force must be finite, got {force_n!r}")
        mn = int(round(force_n * 1000.0))
        mn = max(-(2**31), min(2**31 - 1, mn))
        return cls(mn, answers & 0xFFFF, enable)

    @property
    def force_n(self) -> float:
        return self.force_mn / 1000.0

    def pack(self) -> bytes:
        _check_range("force_mn", self.force_mn, -(2**31), 2**31 - 1)
        _check_range("answers", self.answers, 0, 0xFFFF)
        return self.FMT.pack(self.force_mn, self.answers, 1 if self.enable else 0, 0)

    @classmethod
    def unpack(cls, payload: bytes) -> ForceCommand:
        _length(payload, cls.FMT.size, "FORCE_COMMAND")
        force, answers, flags, rsv = cls.FMT.unpack(payload)
        if flags & ~1 or rsv:
            raise ProtocolError("FORCE_COMMAND undefined flag or reserved bits set", reason="length")
        return cls(force, answers, bool(flags & 1))


@dataclass(frozen=True)
class Config:
    """CONFIG (host -> board): applied atomically when valid and the amplifier is disabled.

    ``watchdog_us`` within the board's range (HELLO_REPLY), ``0 < force_limit_mn <=
    force_limit_max_mn``, travel limits in counts per cart (enforced when ``travel_limits``),
    ``enc_jump_max`` in counts per tick (0 disables the jump check).
    """

    watchdog_us: int = 20000
    force_limit_mn: int = 10000
    travel_min: tuple[int, int] = (-30000, -30000)
    travel_max: tuple[int, int] = (30000, 30000)
    travel_limits: bool = False
    enc_jump_max: int = 2000
    TYPE: ClassVar[int] = MsgType.CONFIG

    def pack(self) -> bytes:
        _check_range("watchdog_us", self.watchdog_us, 0, 0xFFFFFFFF)
        _check_range("enc_jump_max", self.enc_jump_max, 0, 0xFFFF)
        for v in (self.force_limit_mn, *self.travel_min, *self.travel_max):
            _check_range("limit", v, -(2**31), 2**31 - 1)
        return struct.pack(
            "<IiiiiiHH", self.watchdog_us, self.force_limit_mn, self.travel_min[0], self.travel_max[0],
            self.travel_min[1], self.travel_max[1], 1 if self.travel_limits else 0, self.enc_jump_max,
        )

    @classmethod
    def unpack(cls, payload: bytes) -> Config:
        _length(payload, 28, "CONFIG")
        wd, fl, mn1, mx1, mn2, mx2, flags, jump = struct.unpack("<IiiiiiHH", payload)
        if flags & ~1:
            raise ProtocolError("CONFIG undefined flag bits set", reason="length")
        return cls(wd, fl, (mn1, mn2), (mx1, mx2), bool(flags & 1), jump)


@dataclass(frozen=True)
class ClearFault:
    """CLEAR_FAULT (host -> board): clear the latched fault bits in ``mask`` whose cause is gone.

    Answered by ACK, or NACK(STILL_ACTIVE) when some cause persists. It never enables: the next
    FORCE_COMMAND with ``enable`` does.
    """

    mask: int = 0xFFFF
    TYPE: ClassVar[int] = MsgType.CLEAR_FAULT

    def pack(self) -> bytes:
        _check_range("mask", self.mask, 0, 0xFFFF)
        return struct.pack("<HH", self.mask, 0)

    @classmethod
    def unpack(cls, payload: bytes) -> ClearFault:
        _length(payload, 4, "CLEAR_FAULT")
        mask, rsv = struct.unpack("<HH", payload)
        if rsv:
            raise ProtocolError("CLEAR_FAULT reserved field not zero", reason="length")
        return cls(mask)


@dataclass(frozen=True)
class Estop:
    """ESTOP (host -> board): zero force and disable at once; latches Fault.ESTOP. Empty payload."""

    TYPE: ClassVar[int] = MsgType.ESTOP

    def pack(self) -> bytes:
        return b""

    @classmethod
    def unpack(cls, payload: bytes) -> Estop:
        _length(payload, 0, "ESTOP")
        return cls()


@dataclass(frozen=True)
class Zero:
    """ZERO (host -> board): set encoder counts to 0 (bit 0 cart 1, bit 1 cart 2); refused while enabled."""

    mask: int = 0x3
    TYPE: ClassVar[int] = MsgType.ZERO

    def pack(self) -> bytes:
        _check_range("mask", self.mask, 0, 3)
        return struct.pack("<BBH", self.mask, 0, 0)

    @classmethod
    def unpack(cls, payload: bytes) -> Zero:
        _length(payload, 4, "ZERO")
        mask, r1, r2 = struct.unpack("<BBH", payload)
        if mask & ~3 or r1 or r2:
            raise ProtocolError("ZERO undefined or reserved bits set", reason="length")
        return cls(mask)


@dataclass(frozen=True)
class HelloReply:
    """HELLO_REPLY (board -> host): versions and capabilities of the board."""

    proto_major: int
    proto_minor: int
    fw_version: tuple[int, int, int]
    dac_bits: int
    caps: int
    sample_period_us: int
    counts_per_m: tuple[float, float]
    force_limit_max_mn: int
    force_limit_mn: int
    dac_full_scale_mn: int
    watchdog_min_us: int
    watchdog_max_us: int
    watchdog_us: int
    TYPE: ClassVar[int] = MsgType.HELLO_REPLY
    FMT: ClassVar[struct.Struct] = struct.Struct("<BBBBBBHIffiiiIII")

    @property
    def sample_rate_hz(self) -> float:
        return 1e6 / self.sample_period_us if self.sample_period_us else math.nan

    def pack(self) -> bytes:
        return self.FMT.pack(
            self.proto_major, self.proto_minor, *self.fw_version, self.dac_bits, self.caps,
            self.sample_period_us, *self.counts_per_m, self.force_limit_max_mn, self.force_limit_mn,
            self.dac_full_scale_mn, self.watchdog_min_us, self.watchdog_max_us, self.watchdog_us,
        )

    @classmethod
    def unpack(cls, payload: bytes) -> HelloReply:
        _length(payload, cls.FMT.size, "HELLO_REPLY")
        v = cls.FMT.unpack(payload)
        return cls(v[0], v[1], (v[2], v[3], v[4]), v[5], v[6], v[7], (v[8], v[9]), v[10], v[11], v[12], v[13], v[14], v[15])

    def check(self, link: Caps) -> None:
        """Refuse a reply no board of this protocol can send (docs/protocol.md 5.7, the host's HELLO checks).

        ``link`` is the capability bit of the link the reply came over. The ranges are those the
        firmware checks of its own board at init (``ecpfw_init``), so a reply outside them is a
        broken or foreign board, never a valid one. Raises :class:`ProtocolError` naming the field.
        """
        for name, problem in self._problems(link):
            raise ProtocolError(f"HELLO_REPLY.{name} {problem}", reason="value")

    def _problems(self, link: Caps) -> Iterable[tuple[str, str]]:
        period, cpm = self.sample_period_us, self.counts_per_m
        if self.caps & ~CAPS_KNOWN:
            yield "caps", f"= {self.caps:#06x} has undefined bits {self.caps & ~CAPS_KNOWN:#06x}"
        if not self.caps & link:
            yield "caps", f"= {self.caps:#06x} does not include the link it came over ({link.name})"
        if not 2 <= self.dac_bits <= 16:
            yield "dac_bits", f"= {self.dac_bits} is outside 2 .. 16"
        if not 0 < period <= MAX_SAMPLE_PERIOD_US:
            yield "sample_period_us", f"= {period} is outside 1 .. {MAX_SAMPLE_PERIOD_US} us"
        for i in (0, 1):
            if not (math.isfinite(cpm[i]) and 0.0 < cpm[i] <= MAX_COUNTS_PER_M):
                yield f"counts_per_m[{i}]", f"= {cpm[i]!r} is outside (0, {MAX_COUNTS_PER_M:g}] counts/m"
        if not 0 < self.force_limit_max_mn <= 32767:
            yield "force_limit_max_mn", f"= {self.force_limit_max_mn} mN is outside 1 .. 32767 mN"
        if not self.force_limit_max_mn <= self.dac_full_scale_mn <= MAX_DAC_FULL_SCALE_MN:
            yield "dac_full_scale_mn", (f"= {self.dac_full_scale_mn} mN: the ceiling force_limit_max_mn = {self.force_limit_max_mn} mN "
                                        f"must be reachable without saturating the DAC, and full scale at most {MAX_DAC_FULL_SCALE_MN} mN")  # fmt: skip
        if not 0 < self.force_limit_mn <= self.force_limit_max_mn:
            yield "force_limit_mn", f"= {self.force_limit_mn} mN is outside 1 .. force_limit_max_mn = {self.force_limit_max_mn} mN"
        wmin, wmax = self.watchdog_min_us, self.watchdog_max_us
        if not 2 * period <= wmin <= wmax <= MAX_WATCHDOG_US:
            yield "watchdog_min_us", (f"/ watchdog_max_us = {wmin} / {wmax} us: need 2 sample periods ({2 * period} us) <= min "
                                      f"<= max <= {MAX_WATCHDOG_US} us")  # fmt: skip
        if not wmin <= self.watchdog_us <= wmax:
            yield "watchdog_us", f"= {self.watchdog_us} us is outside the board's own range {wmin} .. {wmax} us"


@dataclass(frozen=True)
class Telemetry:
    """TELEMETRY (board -> host), one per board sample; the frame's header seq is the sample number.

    ``time_us``: board clock (wraps at 2^32); ``enc``: counts of cart 1 and 2; ``force_mn``: the
    force actually commanded to the amplifier (after clamp, limits and watchdog); ``cmd_seq``:
    header seq of the last accepted FORCE_COMMAND (for round-trip measurement); ``cmd_lag``:
    samples between the one that command answered and this one (255: none or >= 255).
    """

    time_us: int
    enc: tuple[int, int]
    force_mn: int
    status: int
    faults: int
    cmd_seq: int
    cmd_lag: int
    inputs: int
    rx_bad: int
    TYPE: ClassVar[int] = MsgType.TELEMETRY
    FMT: ClassVar[struct.Struct] = struct.Struct("<IiiiHHHBBHH")

    @property
    def force_n(self) -> float:
        return self.force_mn / 1000.0

    def pack(self) -> bytes:
        return self.FMT.pack(self.time_us, *self.enc, self.force_mn, self.status, self.faults, self.cmd_seq,
                             self.cmd_lag, self.inputs, self.rx_bad, 0)

    @classmethod
    def unpack(cls, payload: bytes) -> Telemetry:
        _length(payload, cls.FMT.size, "TELEMETRY")
        t, e1, e2, f, st, fl, cs, lag, inp, bad, rsv = cls.FMT.unpack(payload)
        if rsv:
            raise ProtocolError("TELEMETRY reserved field not zero", reason="length")
        return cls(t, (e1, e2), f, st, fl, cs, lag, inp, bad)


@dataclass(frozen=True)
class FaultReport:
    """FAULT (board -> host): sent when fault bits latch."""

    time_us: int
    faults: int
    new_faults: int
    status: int
    sample: int
    TYPE: ClassVar[int] = MsgType.FAULT
    FMT: ClassVar[struct.Struct] = struct.Struct("<IHHHH")

    def pack(self) -> bytes:
        return self.FMT.pack(self.time_us, self.faults, self.new_faults, self.status, self.sample)

    @classmethod
    def unpack(cls, payload: bytes) -> FaultReport:
        _length(payload, cls.FMT.size, "FAULT")
        return cls(*cls.FMT.unpack(payload))


@dataclass(frozen=True)
class Ack:
    """ACK (board -> host): request ``type`` with header ``seq`` was carried out (``code`` 0)."""

    type: int
    seq: int
    code: int = AckCode.OK
    TYPE: ClassVar[int] = MsgType.ACK
    FMT: ClassVar[struct.Struct] = struct.Struct("<BBH")

    def pack(self) -> bytes:
        return self.FMT.pack(self.type, self.code, self.seq)

    @classmethod
    def unpack(cls, payload: bytes) -> Ack:
        _length(payload, cls.FMT.size, "ACK")
        t, code, seq = cls.FMT.unpack(payload)
        return cls(t, seq, code)


@dataclass(frozen=True)
class Nack(Ack):
    """NACK (board -> host): request refused, ``code`` is an :class:`AckCode` reason."""

    TYPE: ClassVar[int] = MsgType.NACK


Message = Union[Hello, ForceCommand, Config, ClearFault, Estop, Zero, HelloReply, Telemetry, FaultReport, Ack, Nack]

_BY_TYPE: dict[int, Any] = {
    cls.TYPE: cls
    for cls in (Hello, ForceCommand, Config, ClearFault, Estop, Zero, HelloReply, Telemetry, FaultReport, Ack, Nack)
}


# ---- frames -------------------------------------------------------------------------------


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
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}", reason="oversize")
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
        raise ProtocolError(f"frame of {len(raw)} bytes is shorter than header + CRC", reason="short")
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


#: Reasons for rejecting a frame whose CRC matched: not line noise, but a sender speaking another protocol.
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


# ---- CAN ----------------------------------------------------------------------------------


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
        return struct.pack("<hBBB", _sat(self.force_mn, 32767), self.seq & 0xFF, self.answers & 0xFF, 1 if self.enable else 0)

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
        return (_u24le(_sat(self.enc1, _ENC24)) + _u24le(_sat(self.enc2, _ENC24))
                + bytes((self.cmd_seq & 0xFF, self.seq & 0xFF)))

    @classmethod
    def unpack(cls, data: bytes) -> CanTelemetryA:
        _need(data, 8, "TELEM_A")
        return cls(_i24(data[0:3]), _i24(data[3:6]), data[6], data[7])


@dataclass(frozen=True)
class CanTelemetryB:
    """TELEM_B (board -> host): 24-bit board time, status and fault low bytes, int16 mN, sample seq."""

    time_us24: int
    status: int
    faults: int
    force_mn: int
    seq: int
    ID: ClassVar[int] = CanId.TELEM_B

    def pack(self) -> bytes:
        return _u24le(self.time_us24) + struct.pack("<BBhB", self.status & 0xFF, self.faults & 0xFF,
                                                      _sat(self.force_mn, 32767), self.seq & 0xFF)

    @classmethod
    def unpack(cls, data: bytes) -> CanTelemetryB:
        _need(data, 8, "TELEM_B")
        t = data[0] | data[1] << 8 | data[2] << 16
        st, fl, f, seq = struct.unpack("<BBhB", data[3:8])
        return cls(t, st, fl, f, seq)


@dataclass(frozen=True)
class CanControl:
    """CONTROL (host -> board): ``op`` HELLO (arg = major | minor << 8), CLEAR_FAULT (arg = mask), ZERO (arg = mask)."""

    op: int
    seq: int
    arg: int = 0
    ID: ClassVar[int] = CanId.CONTROL

    @classmethod
    def hello(cls, seq: int, major: int = PROTO_MAJOR, minor: int = PROTO_MINOR) -> CanControl:
        return cls(CanOp.HELLO, seq, major | minor << 8)

    @classmethod
    def clear_fault(cls, seq: int, mask: int = 0xFFFF) -> CanControl:
        return cls(CanOp.CLEAR_FAULT, seq, mask)

    @classmethod
    def zero(cls, seq: int, mask: int = 3) -> CanControl:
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
    """ACK (board -> host): ``kind`` is the serial MsgType of the request, ``code`` an AckCode, ``ref`` its seq or page."""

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
    """CONFIG (host -> board): one staged page, ``value`` as 32 bits (signed pages are two's complement)."""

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
            raise ProtocolError(f"CONFIG page {CanConfigPage(page).name}: value {value:#x} does not fit the field", reason="length")
        return cls(page, value)


def config_value_fits(page: int, value: int) -> bool:
    """Whether ``value`` fits CAN CONFIG page ``page`` without truncation or undefined bits (COMMIT: 0)."""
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


CanMessage = Union[CanEstop, CanFault, CanForceCommand, CanTelemetryA, CanTelemetryB, CanControl, CanAck, CanConfig, CanInfo]
_CAN_BY_ID: dict[int, Any] = {
    cls.ID: cls
    for cls in (CanEstop, CanFault, CanForceCommand, CanTelemetryA, CanTelemetryB, CanControl, CanAck, CanConfig, CanInfo)
}


def can_encode(msg: CanMessage) -> tuple[int, bytes]:
    """(arbitration id, data) of a CAN message, as in the DBC."""
    return int(msg.ID), msg.pack()


def can_decode(arbitration_id: int, data: bytes | bytearray) -> CanMessage:
    """Typed message of a received frame. Raises :class:`ProtocolError` for foreign IDs (reason ``"type"``) or bad content."""
    cls = _CAN_BY_ID.get(arbitration_id)
    if cls is None:
        raise ProtocolError(f"CAN id 0x{arbitration_id:03x} is not part of the protocol", reason="type")
    return cls.unpack(bytes(data))


def config_pages(cfg: Config) -> list[CanConfig]:
    """The CONFIG frames that set ``cfg`` over CAN, COMMIT last (send them one at a time, waiting for each ACK)."""
    P = CanConfigPage
    vals = [
        (P.WATCHDOG_US, cfg.watchdog_us), (P.FORCE_LIMIT_MN, cfg.force_limit_mn),
        (P.TRAVEL_MIN1, cfg.travel_min[0]), (P.TRAVEL_MAX1, cfg.travel_max[0]),
        (P.TRAVEL_MIN2, cfg.travel_min[1]), (P.TRAVEL_MAX2, cfg.travel_max[1]),
        (P.FLAGS, 1 if cfg.travel_limits else 0), (P.ENC_JUMP_MAX, cfg.enc_jump_max),
    ]
    return [CanConfig(int(p), v & 0xFFFFFFFF) for p, v in vals] + [CanConfig(int(P.COMMIT), 0)]


def info_pages(reply: HelloReply) -> list[CanInfo]:
    """The INFO frames of a HELLO reply (what the board sends over CAN), pages 0..10."""
    P = CanInfoPage
    u32, i32, f32 = (lambda v: struct.pack("<I", v)), (lambda v: struct.pack("<i", v)), (lambda v: struct.pack("<f", v))
    return [
        CanInfo(P.VERSIONS, bytes((reply.proto_major, reply.proto_minor, reply.fw_version[0], reply.fw_version[1]))),
        CanInfo(P.BOARD, bytes((reply.fw_version[2], reply.dac_bits)) + struct.pack("<H", reply.caps)),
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
    """Collects INFO pages; :meth:`feed` returns the :class:`HelloReply` once all 11 pages arrived."""

    def __init__(self) -> None:
        self._pages: dict[int, bytes] = {}

    def feed(self, info: CanInfo) -> HelloReply | None:
        if info.page == CanInfoPage.VERSIONS:
            self._pages.clear()
        self._pages[info.page] = info.raw
        if len(self._pages) < len(CanInfoPage):
            return None
        p = self._pages
        P = CanInfoPage
        u32 = lambda k: struct.unpack("<I", p[k])[0]  # noqa: E731
        i32 = lambda k: struct.unpack("<i", p[k])[0]  # noqa: E731
        f32 = lambda k: struct.unpack("<f", p[k])[0]  # noqa: E731
        v, b = p[P.VERSIONS], p[P.BOARD]
        return HelloReply(
            v[0], v[1], (v[2], v[3], b[0]), b[1], struct.unpack("<H", b[2:4])[0], u32(P.SAMPLE_PERIOD_US),
            (f32(P.COUNTS_PER_M1), f32(P.COUNTS_PER_M2)), i32(P.FORCE_LIMIT_MAX_MN), i32(P.FORCE_LIMIT_MN),
            i32(P.DAC_FULL_SCALE_MN), u32(P.WATCHDOG_MIN_US), u32(P.WATCHDOG_MAX_US), u32(P.WATCHDOG_US),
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
        if isinstance(msg, CanTelemetryA):
            if self._a is not None:
                self.unpaired += 1
            self._a = msg
            return None
        a, self._a = self._a, None
        if a is None or a.seq != msg.seq:
            self.unpaired += 1 + (a is not None)
            return None
        return CanSample(msg.seq, (a.enc1, a.enc2), a.cmd_seq, msg.time_us24, msg.status, msg.faults, msg.force_mn)


def undefined_bits(msg: HelloReply | Telemetry | FaultReport | CanFault) -> dict[str, int]:
    """The undefined bits set in each flag word of a board -> host message (``{}``: none).

    The codec decodes such a message (its layout is valid); the receiver must fail closed on it
    (docs/protocol.md section 1): the host stops applying force and names the bits.
    """
    words: tuple[tuple[str, int, int], ...]
    if isinstance(msg, HelloReply):
        words = (("caps", msg.caps, CAPS_KNOWN),)
    elif isinstance(msg, Telemetry):
        words = (("status", msg.status, STATUS_KNOWN), ("faults", msg.faults, FAULT_KNOWN), ("inputs", msg.inputs, INPUT_KNOWN))
    elif isinstance(msg, FaultReport):
        words = (("faults", msg.faults, FAULT_KNOWN), ("new_faults", msg.new_faults, FAULT_KNOWN), ("status", msg.status, STATUS_KNOWN))
    else:
        words = (("faults", msg.faults, FAULT_KNOWN), ("new_faults", msg.new_faults, FAULT_KNOWN))
    return {name: value & ~known for name, value, known in words if value & ~known}


def iter_frames(chunks: Iterable[bytes]) -> Iterable[Frame]:
    """Convenience: decode an iterable of byte chunks with one :class:`FrameDecoder`."""
    dec = FrameDecoder()
    for chunk in chunks:
        yield from dec.feed(chunk)
