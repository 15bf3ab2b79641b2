"""The message set of the wire protocol: types, flag bits, and one frozen dataclass per message with
``pack()``/``unpack()`` of its payload (firmware: ``core/proto.h``, ``core/proto.c``).

Units on the wire are integers: force in millinewtons, positions in encoder counts, time in
microseconds. :meth:`ForceCommand.from_newtons` is the one place where a float force in N becomes
a wire value, and it refuses NaN and infinities.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Any, ClassVar, Union, get_args

from ecp_rt.protocol.errors import ProtocolError

PROTO_MAJOR = 2
PROTO_MINOR = 0

MAX_PAYLOAD = 48  # bytes, the longest payload of any message

#: Bounds of a board's facts (HELLO_REPLY), the same as the firmware's own check at init.
MAX_SAMPLE_PERIOD_US = 100_000
MAX_COUNTS_PER_M = 1e9
MAX_DAC_FULL_SCALE_MN = 1_000_000
MAX_WATCHDOG_US = 10_000_000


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
DISABLING_FAULTS = (
    Fault.WATCHDOG
    | Fault.ESTOP
    | Fault.ENC_JUMP
    | Fault.AMP_FAULT
    | Fault.LSW_WIRING
    | Fault.ENC_RANGE
)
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


# : The bits this protocol version defines in each flag word; any other bit is undefined
# (docs/protocol.md 1).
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
        raise ProtocolError(
            f"{what} payload is {len(payload)} bytes, expected {want}", reason="length"
        )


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
        mn = round(force_n * 1000.0)
        mn = max(-(2**31), min(2**31 - 1, mn))
        return cls(mn, answers & 0xFFFF, enable)

    @property
    def force_n(self) -> float:
        """The force in newtons."""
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
            raise ProtocolError(
                "FORCE_COMMAND undefined flag or reserved bits set", reason="length"
            )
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
            "<IiiiiiHH",
            self.watchdog_us,
            self.force_limit_mn,
            self.travel_min[0],
            self.travel_max[0],
            self.travel_min[1],
            self.travel_max[1],
            1 if self.travel_limits else 0,
            self.enc_jump_max,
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
    """ZERO (host -> board): set encoder counts to 0 (bit 0 cart 1, bit 1 cart 2); refused while
    enabled."""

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
        """The board's sample rate (Hz), from its period; NaN for a period of 0."""
        return 1e6 / self.sample_period_us if self.sample_period_us else math.nan

    def pack(self) -> bytes:
        return self.FMT.pack(
            self.proto_major,
            self.proto_minor,
            *self.fw_version,
            self.dac_bits,
            self.caps,
            self.sample_period_us,
            *self.counts_per_m,
            self.force_limit_max_mn,
            self.force_limit_mn,
            self.dac_full_scale_mn,
            self.watchdog_min_us,
            self.watchdog_max_us,
            self.watchdog_us,
        )

    @classmethod
    def unpack(cls, payload: bytes) -> HelloReply:
        _length(payload, cls.FMT.size, "HELLO_REPLY")
        v = cls.FMT.unpack(payload)
        return cls(
            v[0],
            v[1],
            (v[2], v[3], v[4]),
            v[5],
            v[6],
            v[7],
            (v[8], v[9]),
            v[10],
            v[11],
            v[12],
            v[13],
            v[14],
            v[15],
        )

    def check(self, link: Caps) -> None:
        """Refuse a reply no board of this protocol can send (docs/protocol.md 5.7, the host's HELLO
        checks).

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
                yield (
                    f"counts_per_m[{i}]",
                    f"= {cpm[i]!r} is outside (0, {MAX_COUNTS_PER_M:g}] counts/m",
                )
        if not 0 < self.force_limit_max_mn <= 32767:
            yield "force_limit_max_mn", f"= {self.force_limit_max_mn} mN is outside 1 .. 32767 mN"
        if not self.force_limit_max_mn <= self.dac_full_scale_mn <= MAX_DAC_FULL_SCALE_MN:
            yield (
                "dac_full_scale_mn",
                (
                    f"= {self.dac_full_scale_mn} mN: the ceiling force_limit_max_mn = "
                    f"{self.force_limit_max_mn} mN "
                    "must be reachable without saturating the DAC, and full scale at most "
                    f"{MAX_DAC_FULL_SCALE_MN} mN"
                ),
            )
        if not 0 < self.force_limit_mn <= self.force_limit_max_mn:
            yield (
                "force_limit_mn",
                f"= {self.force_limit_mn} mN is outside 1 .. force_limit_max_mn = "
                f"{self.force_limit_max_mn} mN",
            )
        wmin, wmax = self.watchdog_min_us, self.watchdog_max_us
        if not 2 * period <= wmin <= wmax <= MAX_WATCHDOG_US:
            yield (
                "watchdog_min_us",
                (
                    f"/ watchdog_max_us = {wmin} / {wmax} us: need 2 sample periods ({2 * period} "
                    "us) <= min "
                    f"<= max <= {MAX_WATCHDOG_US} us"
                ),
            )
        if not wmin <= self.watchdog_us <= wmax:
            yield (
                "watchdog_us",
                f"= {self.watchdog_us} us is outside the board's own range {wmin} .. {wmax} us",
            )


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
        """The force in newtons."""
        return self.force_mn / 1000.0

    def pack(self) -> bytes:
        return self.FMT.pack(
            self.time_us,
            *self.enc,
            self.force_mn,
            self.status,
            self.faults,
            self.cmd_seq,
            self.cmd_lag,
            self.inputs,
            self.rx_bad,
            0,
        )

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


Message = Union[  # noqa: UP007 - a runtime alias: Python 3.11 cannot `|` the classes here
    Hello,
    ForceCommand,
    Config,
    ClearFault,
    Estop,
    Zero,
    HelloReply,
    Telemetry,
    FaultReport,
    Ack,
    Nack,
]

_BY_TYPE: dict[int, Any] = {cls.TYPE: cls for cls in get_args(Message)}


def undefined_bits(msg: object) -> dict[str, int]:
    """The undefined bits set in each flag word of a board -> host message (``{}``: none).

    The words are ``caps`` (HELLO_REPLY), ``status``, ``faults``, ``inputs`` (TELEMETRY),
    ``faults``, ``new_faults``, ``status`` (FAULT, also the CAN FAULT frame). The codec decodes such
    a message (its layout is valid); the receiver must fail closed on it (docs/protocol.md section
    1.1): the host stops applying force and names the bits.
    """
    known = {
        "caps": CAPS_KNOWN,
        "status": STATUS_KNOWN,
        "faults": FAULT_KNOWN,
        "new_faults": FAULT_KNOWN,
        "inputs": INPUT_KNOWN,
    }
    out = {}
    for name, mask in known.items():
        value = getattr(msg, name, None)
        if isinstance(value, int) and value & ~mask:
            out[name] = value & ~mask
    return out
