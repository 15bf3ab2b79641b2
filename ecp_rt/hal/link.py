"""What the serial and CAN drivers share: the protocol flows, link supervision and status mapping.

:class:`LinkBoard` is the interface board over one link (wire protocol, ``docs/protocol.md``); its
subclasses (:class:`ecp_rt.hal.serial.SerialBoard`, :class:`ecp_rt.hal.can.CanBoard`)
only move frames. Lifecycle (:class:`ecp_rt.hal.board.Board`):

- :meth:`~LinkBoard.open`: HELLO -> the board's HELLO reply (protocol major version and the encoder
  resolution checked against the configuration), then CONFIG (watchdog ``board.watchdog_timeout_s``,
  force limit ``actuator.force_limit_n``, travel limits ``safety.travel_*_m`` and jump limit
  ``safety.max_step_m`` in counts, via :class:`~ecp_rt.hal.board.Units`) -> ACK, then the first
  telemetry. The amplifier is off.
- :meth:`~LinkBoard.enable`: CLEAR_FAULT -> ACK, then a force command (0 N, ENABLE) until a sample
  that consumed it shows the amplifier on (or the refusal, as a
  :class:`~ecp_rt.hal.board.BoardError`).
- :meth:`~LinkBoard.read_sample` / :meth:`~LinkBoard.write_force`: one telemetry sample in, one
  force command (mN, clamped by :meth:`Units.safe_force`, ``answers`` = the sample it was computed
  from) out.
- :meth:`~LinkBoard.close`: zero force and disable (confirmed by a sample when the link allows),
  then the port is closed. The board's watchdog covers a host that dies without closing.

Link supervision (:class:`LinkMonitor`): bad frames (by reason), duplicated and stale samples
(dropped, never returned), sequence gaps and lost samples, silences, the board's own count of bad
frames from us. Isolated errors are counted only; a burst (more than :data:`LINK_ERROR_BURST` errors
with fewer than 1 in :data:`LINK_ERROR_LEAK` good samples in between), a run of lost samples longer
than ``board.link_timeout_s`` or a silence that long latches
:attr:`~ecp_rt.hal.board.Status.LINK_FAULT` on every following sample until
:meth:`~LinkBoard.enable`; from then on the driver itself commands zero force and disable. A port
that fails (cable pulled, device gone) raises :class:`~ecp_rt.hal.board.BoardError` from every
call but :meth:`~LinkBoard.close`.
:meth:`~LinkBoard.link_stats` returns every counter by name, for the run log.
"""

from __future__ import annotations

import abc
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntFlag
from typing import Any, NamedTuple, TypeVar

from ecp_rt import protocol as p
from ecp_rt.config import RigConfig
from ecp_rt.hal.board import (
    ZERO_BOTH,
    Board,
    BoardError,
    BoardInfo,
    BoardInitError,
    BoardOperationError,
    BoardSample,
    BoardTimeout,
    Status,
    Units,
)

__all__ = [
    "LINK_ERROR_BURST",
    "LINK_ERROR_LEAK",
    "BoardLimits",
    "BoardWords",
    "LinkBoard",
    "LinkMonitor",
    "bit_names",
    "fault_names",
    "map_status",
]


# : Errors (bad frames, lost/duplicated/stale samples, frames the board rejected) tolerated in a
# burst.
LINK_ERROR_BURST = 10
# : One error is forgiven per this many good samples: a sustained error rate above 1/LEAK latches
# a fault.
LINK_ERROR_LEAK = 20


_ST, _FL = p.Status, p.Fault
_HAL_ENABLED = int(Status.ENABLED)
_HAL_FAULTS = int(Status.faults())
_A = TypeVar("_A")  # the answer type of LinkBoard._exchange
_FAULT_MAP = (
    (int(_FL.WATCHDOG), int(Status.WATCHDOG_TRIPPED)),
    (int(_FL.ESTOP), int(Status.ESTOP)),
    (int(_FL.ENC_JUMP | _FL.ENC_RANGE), int(Status.ENCODER_FAULT)),
    (int(_FL.AMP_FAULT | _FL.LSW_WIRING), int(Status.BOARD_FAULT)),
)
_INPUT_MAP = (  # inputs that stop a run even before the board latches their fault
    (int(p.Input.ESTOP), int(Status.ESTOP)),
    (int(p.Input.AMP_FAULT), int(Status.BOARD_FAULT)),
)
_STATUS_MAP = (
    (int(_ST.ENABLED), int(Status.ENABLED)),
    (int(_ST.AT_SWITCH), int(Status.LIMIT_SWITCH)),
    (int(_ST.PAST_TRAVEL), int(Status.TRAVEL_LIMIT)),
    (int(_ST.CLAMPED), int(Status.FORCE_CLAMPED)),
)


@dataclass(frozen=True)
class BoardWords:
    """The board's own words of one sample, raw, as far as the link carries them.

    ``narrow``: a CAN sample, whose ``status`` is the low byte of the board's and whose ``faults``
    is the low byte joined with the bits above it from the latest FAULT frame; ``inputs`` is None
    there (not on the CAN link).
    """

    status: int
    faults: int
    inputs: int | None = None
    narrow: bool = False

    def as_dict(self) -> dict[str, Any]:
        """The words and their names, for the run log's ``fault`` event."""
        return {
            "status": self.status,
            "status_bits": bit_names(p.Status, self.status),
            "faults": self.faults,
            "fault_bits": bit_names(p.Fault, self.faults),
            "inputs": self.inputs,
            "input_bits": None if self.inputs is None else bit_names(p.Input, self.inputs),
            "narrow": self.narrow,
        }


def bit_names(flags: type[IntFlag], word: int) -> str:
    """``"ENABLED|SESSION"`` for a word of ``flags``; undefined bits as ``bit12``; ``"none"`` for
    0."""
    names = [f.name for f in flags if word & f and f.name]
    known = sum(int(f) for f in flags)
    names += [f"bit{i}" for i in range(16) if word & ~known & (1 << i)]
    return "|".join(names) if names else "none"


def map_status(words: BoardWords) -> tuple[int, str | None]:
    """The :class:`ecp_rt.hal.board.Status` bits of a sample, and what in the board's words the host
    cannot accept.

    The fail-closed rule (docs/protocol.md 4): disabling faults map to the HAL's fault bits
    (watchdog, e-stop, encoder, board); AT_SWITCH and PAST_TRAVEL become LIMIT_SWITCH and
    TRAVEL_LIMIT, the warnings (LIMIT_HIT, TRAVEL_HIT, TICK_LATE) nothing. Anything else the host
    cannot interpret (an undefined bit, status.FAULT without a disabling fault it knows, words that
    contradict each other, a board without our session or configuration) is returned as the second
    item, and the caller adds :attr:`~ecp_rt.hal.board.Status.PROTOCOL_FAULT`: it stops the run.
    """
    out = 0
    for board_bit, hal_bit in _STATUS_MAP:
        if words.status & board_bit:
            out |= hal_bit
    for board_bits, hal_bit in _FAULT_MAP:
        if words.faults & board_bits:
            out |= hal_bit
    for input_bits, hal_bit in _INPUT_MAP:
        if (words.inputs or 0) & input_bits:
            out |= hal_bit
    problems = _contradictions(words)
    return out, "; ".join(problems) if problems else None


def _contradictions(words: BoardWords) -> list[str]:
    st, fl, inp = words.status, words.faults, words.inputs
    S, F = p.Status, p.Fault
    visible_st = 0xFF if words.narrow else 0xFFFF
    problems = []
    for name, word, known in (
        ("status", st, p.STATUS_KNOWN),
        ("faults", fl, p.FAULT_KNOWN),
        ("inputs", inp or 0, p.INPUT_KNOWN),
    ):
        if word & ~known:
            problems.append(f"undefined {name} bits {word & ~known:#06x}")
    disabling = fl & p.DISABLING_FAULTS
    if st & S.FAULT and not disabling:
        where = " (on CAN the bits above 7 come only with the FAULT frame)" if words.narrow else ""
        problems.append(
            f"status.FAULT without a disabling fault the host knows (faults {fl:#06x}){where}"
        )
    if disabling & (0xFF if words.narrow else 0xFFFF) and not st & S.FAULT:
        problems.append(f"disabling fault {bit_names(F, disabling)} without status.FAULT")
    if not st & S.SESSION:
        problems.append(
            "the board reports no session with this host (reset, or a HELLO from elsewhere)"
        )
    if st & S.ENABLE_REFUSED:
        problems.append("the board refuses to enable the amplifier (status.ENABLE_REFUSED)")
    if st & S.LIMIT_BLOCK and not st & (S.AT_SWITCH | S.PAST_TRAVEL):
        problems.append("status.LIMIT_BLOCK without a limit switch or travel limit reached")
    if st & (S.CLAMPED | S.LIMIT_BLOCK) and not st & S.ENABLED:
        problems.append("status.CLAMPED / LIMIT_BLOCK while the amplifier is disabled")
    if visible_st & S.WARNING:
        if bool(st & S.WARNING) != bool(fl & p.WARNING_FAULTS):
            problems.append(
                f"status.WARNING {'set' if st & S.WARNING else 'clear'} but warning faults "
                f"{fl & p.WARNING_FAULTS:#06x}"
            )
        if not st & S.CONFIGURED:
            problems.append(
                "the board runs on its defaults, not the host's CONFIG (status.CONFIGURED clear: "
                "reset?)"
            )
    if inp is not None:
        switches = inp & (p.Input.LSW1_NEG | p.Input.LSW1_POS | p.Input.LSW2_NEG | p.Input.LSW2_POS)
        if bool(switches) != bool(st & S.AT_SWITCH):
            problems.append(
                f"limit-switch inputs {switches:#04x} but status.AT_SWITCH "
                f"{'set' if st & S.AT_SWITCH else 'clear'}"
            )
        if inp & p.Input.AMP_FAULT and not fl & F.AMP_FAULT:
            problems.append("amplifier-fault input active without the AMP_FAULT fault")
        if inp & p.Input.ESTOP and not fl & F.ESTOP:
            problems.append("e-stop input active without the ESTOP fault")
    return problems


def fault_names(faults: int) -> str:
    """``"WATCHDOG|ESTOP"`` for a board fault word (undefined bits as ``bit12``), ``"none"`` when
    0."""
    return bit_names(p.Fault, faults)


class _Queued(NamedTuple):
    """A received sample waiting for :meth:`LinkBoard.read_sample`, with what the driver knows of
    it."""

    sample: BoardSample
    seq_raw: int  # the sample number as on the wire
    cmd_seq: int  # the command seq the board echoed
    words: BoardWords
    problem: str | None  # what in the words the host could not accept


def code_name(code: int) -> str:
    """The name of an ACK/NACK code, also for a code this protocol does not define."""
    try:
        return p.AckCode(code).name
    except ValueError:
        return f"undefined code {code}"


def _after(seq: int, ref: int) -> bool:
    """Whether sample number ``seq`` comes after ``ref`` (32-bit numbers, modulo 2^32)."""
    return 0 < (seq - ref) & 0xFFFFFFFF < 0x80000000


def _us(seconds: float) -> int:
    """Seconds to the wire's integer microseconds."""
    return round(seconds * 1e6)


@dataclass(frozen=True)
class BoardLimits:
    """What the driver configures on the board, from the rig configuration (converted by
    :class:`Units`)."""

    watchdog_us: int
    force_limit_mn: int
    travel_min: tuple[int, int]
    travel_max: tuple[int, int]
    enc_jump_max: int

    @classmethod
    def from_config(cls, cfg: RigConfig, units: Units) -> BoardLimits:
        """``board.watchdog_timeout_s``, ``actuator.force_limit_n``, ``safety.travel_*_m`` and
        ``safety.max_step_m``."""
        safety = cfg.safety
        tmin, tmax = safety.travel_min_m, safety.travel_max_m  # ordered: config.py checks it
        step = units.m_to_counts((safety.max_step_m, safety.max_step_m))
        return cls(
            watchdog_us=_us(cfg.board.watchdog_timeout_s),
            force_limit_mn=Units.newton_to_millinewton(units.force_limit_n),
            travel_min=units.m_to_counts((tmin, tmin)),
            travel_max=units.m_to_counts((tmax, tmax)),
            enc_jump_max=min(0xFFFF, max(1, *step)),
        )

    def check(self, reply: p.HelloReply, units: Units) -> None:
        """Raise :class:`BoardError` when the board cannot take this configuration or measures
        differently."""
        for cart in (0, 1):
            board_cpm, cfg_cpm = float(reply.counts_per_m[cart]), float(units.counts_per_m[cart])
            if not (math.isfinite(board_cpm) and abs(board_cpm - cfg_cpm) <= 1e-6 * abs(cfg_cpm)):
                raise BoardInitError(
                    f"encoder resolution mismatch on cart {cart + 1}: the board reports "
                    f"{board_cpm:.9g} counts/m, "
                    f"the configuration has encoder.counts_per_m = {cfg_cpm:.9g}; positions would "
                    "be wrong by a "
                    "factor, so the board is not used (fix the configuration or the board's "
                    "encoder setup)"
                )
        if not reply.watchdog_min_us <= self.watchdog_us <= reply.watchdog_max_us:
            raise BoardInitError(
                f"board.watchdog_timeout_s = {self.watchdog_us / 1e6:g} s is outside the board's "
                "accepted range "
                f"{reply.watchdog_min_us / 1e6:g} .. {reply.watchdog_max_us / 1e6:g} s"
            )
        if not 0 < self.force_limit_mn <= reply.force_limit_max_mn:
            raise BoardInitError(
                f"actuator.force_limit_n = {self.force_limit_mn / 1000:g} N exceeds the board's "
                "ceiling of "
                f"{reply.force_limit_max_mn / 1000:g} N"
            )

    def message(self) -> p.Config:
        """The CONFIG message (travel limits enforced by the board)."""
        return p.Config(
            self.watchdog_us,
            self.force_limit_mn,
            self.travel_min,
            self.travel_max,
            True,
            self.enc_jump_max,
        )


class LinkMonitor:
    """Sequence, board time and health of the sample stream of one link (serial or CAN).

    ``seq_bits`` / ``time_bits``: widths of the sample number and the microsecond board clock on the
    wire (16/32 on serial, 8/24 on CAN). The sample gap is inferred from the board time and made
    consistent with the narrow sequence number, so wraps and long gaps are unambiguous; a sample
    with the previous one's number and time is a duplicate, one whose time lies behind is stale.
    """

    def __init__(
        self, seq_bits: int, time_bits: int, period_us: int, link_timeout_s: float
    ) -> None:
        self._seq_mod = 1 << seq_bits
        self._time_mod = 1 << time_bits
        self.period_us = period_us
        self.link_timeout_s = link_timeout_s
        self._max_gap = max(1, int(link_timeout_s * 1e6 // period_us))
        self.counters: dict[str, int] = {
            "samples": 0,
            "seq_gaps": 0,
            "samples_lost": 0,
            "duplicates": 0,
            "stale": 0,
            "stalls": 0,
            "bad_frames": 0,
            "board_rx_bad": 0,
            "faults_latched": 0,
        }
        self.max_silence_s = 0.0
        self.fault: str | None = None
        self._bucket = 0.0
        self._last_seq_raw = 0
        self._last_time_raw = 0
        self._seq = -1  # unwrapped sample number of the last accepted sample (-1: none yet)
        self._time_us = 0
        self._board_rx_bad: int | None = None
        self.last_rx = time.monotonic()
        self._silent = False

    def rearm(self) -> None:
        """Clear a latched link fault and the error burst (explicit re-enable); counters are
        kept."""
        self.fault = None
        self._bucket = 0.0
        self.last_rx = time.monotonic()
        self._silent = False

    def _latch(self, message: str) -> None:
        if self.fault is None:
            self.fault = message
            self.counters["faults_latched"] += 1

    def error(self, n: int = 1) -> None:
        """``n`` link errors (bad frames, lost samples, rejected commands) into the burst budget."""
        self._bucket += n
        if self._bucket > LINK_ERROR_BURST:
            self._latch(
                f"link errors: more than {LINK_ERROR_BURST} bad frames / lost samples in a burst "
                f"(counters: {self.summary()})"
            )

    def bad_frame(self, n: int = 1) -> None:
        """A frame from the board that was rejected (CRC, COBS, length, ...)."""
        self.counters["bad_frames"] += n
        self.error(n)

    def summary(self) -> str:
        """The error counters in one line, for the link-fault message."""
        c = self.counters
        return (
            f"{c['bad_frames']} bad frames, {c['samples_lost']} samples lost, {c['duplicates']} "
            "duplicated, "
            f"{c['stale']} stale, {c['board_rx_bad']} rejected by the board"
        )

    def silence(self, now: float) -> None:
        """Called when a wait for data ended empty: a silence longer than the link timeout latches a
        fault."""
        quiet = now - self.last_rx
        if quiet > self.max_silence_s:
            self.max_silence_s = quiet
        if quiet > self.link_timeout_s and not self._silent:
            self._silent = True
            self.counters["stalls"] += 1
            self._latch(
                f"no telemetry from the board for {quiet * 1e3:.0f} ms (board.link_timeout_s = "
                f"{self.link_timeout_s * 1e3:g} ms): link lost or board stalled"
            )

    def board_rx_bad(self, count16: int) -> None:
        """The board's count of frames from us it rejected (mod 2^16), from telemetry."""
        if self._board_rx_bad is not None:
            new = (count16 - self._board_rx_bad) & 0xFFFF
            if new:
                self.counters["board_rx_bad"] += new
                self.error(new)
        self._board_rx_bad = count16

    def accept(self, seq_raw: int, time_raw: int, now: float) -> tuple[int, float] | None:
        """Unwrapped ``(sample number, board time in s)`` of a sample, or None for a duplicate /
        stale one."""
        c = self.counters
        if self._seq >= 0:
            dt = (time_raw - self._last_time_raw) % self._time_mod
            dseq = (seq_raw - self._last_seq_raw) % self._seq_mod
            if dt == 0 and dseq == 0:
                c["duplicates"] += 1
                self.error()
                return None
            gap = dseq + self._seq_mod * round((dt / self.period_us - dseq) / self._seq_mod)
            if dt >= self._time_mod // 2 or gap <= 0:
                c["stale"] += 1
                self.error()
                return None
            if gap > 1:
                lost = gap - 1
                c["seq_gaps"] += 1
                c["samples_lost"] += lost
                # named for what it is, before it also overflows the burst budget
                if lost > self._max_gap:
                    self._latch(
                        f"{lost} samples lost in a row ({lost * self.period_us / 1e3:g} ms > "
                        f"board.link_timeout_s = {self.link_timeout_s * 1e3:g} ms)"
                    )
                self.error(lost)
            else:
                self._bucket = max(0.0, self._bucket - 1.0 / LINK_ERROR_LEAK)
            self._seq += gap
            self._time_us += dt
        else:
            self._seq = seq_raw
            self._time_us = time_raw
        quiet = now - self.last_rx
        if quiet > self.max_silence_s:
            self.max_silence_s = quiet
        self.last_rx = now
        self._silent = False
        self._last_seq_raw, self._last_time_raw = seq_raw, time_raw
        c["samples"] += 1
        return self._seq & 0xFFFFFFFF, self._time_us / 1e6


class LinkBoard(Board):
    """The interface board over one link: the protocol flows and link supervision common to serial
    and CAN.

    Subclasses move the frames: :meth:`_connect`, :meth:`_disconnect`, :meth:`_pump` (receive and
    dispatch, calling :meth:`_on_telemetry`), :meth:`_hello`, :meth:`_configure`,
    :meth:`_clear_faults`, :meth:`_zero`, :meth:`_send_force`, :meth:`_send_estop`,
    :meth:`_continue_after`.
    """

    #: widths on the wire of the sample number and the board clock
    SEQ_BITS = 16
    TIME_BITS = 32
    LINK = "serial"
    # : the HELLO reply's capability bit of this link (a board must say it has the link it
    # answers on)
    LINK_CAP = p.Caps.SERIAL
    # : sends of a request (HELLO, CONFIG, CLEAR_FAULT, ZERO) before the board counts as not
    # answering
    REQUEST_ATTEMPTS = 3

    def __init__(self, cfg: RigConfig, where: str) -> None:
        self.cfg = cfg
        self.units = Units(cfg)
        self.where = where
        self.link_timeout_s = cfg.board.link_timeout_s
        self.limits = BoardLimits.from_config(cfg, self.units)
        self.reply: p.HelloReply | None = None
        self.monitor: LinkMonitor | None = None
        self._open = False
        self._dead: str | None = None
        self._pending: deque[_Queued] = deque()
        self._answers = 0
        self._newest = 0  # seq of the newest sample received
        self._want_enabled = False
        # enabled by enable() and not disabled since: the driver guards the output itself
        self._running = False
        self._dying = False  # inside _lost: the last-gasp sends must not recurse
        self._last_status = 0
        self._last_faults = 0
        self._protocol_fault: str | None = None  # latched: a board frame the host cannot interpret
        # the board's words of the newest sample read ...
        self._read_words: BoardWords | None = None
        self._read_problem: str | None = None  # ... and what in them the host could not accept
        self._cmd_sent: dict[int, float] = {}
        self._rtt: deque[float] = deque(maxlen=4096)
        self._counters: dict[str, int] = {
            "commands_sent": 0,
            "frames_received": 0,
            "unexpected_frames": 0,
            "nacks": 0,
            "fault_reports": 0,
            "request_retries": 0,
            "late_commands": 0,
            "commands_coalesced": 0,
            "protocol_faults": 0,
            "driver_disables": 0,
            "last_gasp_frames": 0,
        }

    # ---- link-specific hooks -------------------------------------------------------------------

    @abc.abstractmethod
    def _connect(self) -> None:
        """Open the port / bus; raise BoardError."""

    @abc.abstractmethod
    def _disconnect(self) -> None:
        """Close the port / bus; never raises."""

    @abc.abstractmethod
    def _pump(self, timeout_s: float) -> bool:
        """Receive what arrives within ``timeout_s`` (at least what is there now) and dispatch it.

        Returns whether anything arrived. Raises BoardError when the port fails.
        """

    @abc.abstractmethod
    def _hello(self) -> p.HelloReply:
        """The version handshake; returns the board's HELLO_REPLY."""

    @abc.abstractmethod
    def _configure(self, cfg: p.Config) -> None:
        """Apply ``cfg`` on the board; raise BoardError when refused."""

    @abc.abstractmethod
    def _clear_faults(self) -> tuple[int, int]:
        """CLEAR_FAULT(all): returns (ack code, faults still latched as far as known)."""

    @abc.abstractmethod
    def _zero(self, mask: int) -> int:
        """ZERO(mask): returns the ack code."""

    @abc.abstractmethod
    def _send_force(self, force_mn: int, answers: int, enable: bool) -> int:
        """Send one force command; returns its sequence number as the board echoes it in cmd_seq."""

    @abc.abstractmethod
    def _send_estop(self) -> None:
        """Send the emergency stop."""

    @abc.abstractmethod
    def _continue_after(self, cmd_seq: int) -> None:
        """Number the next command after ``cmd_seq``, the board's last one (from a previous session,
        maybe), so that an echo of it is never taken for one of ours."""

    # ---- shared machinery ----------------------------------------------------------------------

    def _exchange(
        self, send: Callable[[], int], answer: Callable[[int], _A | None], timeout_s: float
    ) -> _A | None:
        """Request and answer, resent up to :attr:`REQUEST_ATTEMPTS` times (resends are counted).

        ``send`` sends the request and returns what identifies its answer (a seq or a page);
        ``answer(key)`` is the answer received so far, or None. None if no attempt got one within
        ``timeout_s``.
        """
        for attempt in range(self.REQUEST_ATTEMPTS):
            if attempt:
                self._counters["request_retries"] += 1
            key = send()
            deadline = time.monotonic() + timeout_s
            while True:
                got = answer(key)
                if got is not None:
                    return got
                if time.monotonic() >= deadline:
                    break
                self._wait_until(deadline)
        return None

    def _version_refused(self) -> BoardInitError:
        return BoardInitError(
            f"the board ({self.where}) refused wire protocol {p.PROTO_MAJOR}.{p.PROTO_MINOR} "
            "(NACK VERSION): update the firmware or ecp-rt"
        )

    def _lost(self, what: str) -> BoardOperationError:
        """Mark the link dead and return the error to raise, after a last try at zero force,
        disable, ESTOP.

        The port may still carry a frame out even when receiving failed (or the failure was one
        bad moment); the board's watchdog is the backstop when it does not.
        """
        message = f"{self.LINK} link to the board lost ({self.where}): {what}"
        if self._dying or self._dead is not None:
            return BoardOperationError(self._dead or message)
        self._dying = True
        self._want_enabled = self._running = False
        sent = []
        for name, send in (
            ("disable", lambda: self._send_force(0, self._answers, False)),
            ("ESTOP", self._send_estop),
        ):
            try:
                send()
                sent.append(name)
            except BoardError:
                pass
        self._dying = False
        self._counters["last_gasp_frames"] = len(sent)
        tried = " and ".join(sent) + " sent" if sent else "disable and ESTOP could not be sent"
        self._dead = f"{message} ({tried})"
        return BoardOperationError(self._dead)

    def _check(self) -> None:
        if self._dead is not None and not self._dying:
            raise BoardOperationError(self._dead)
        if not self._open:
            raise BoardOperationError(f"the {self.LINK} board ({self.where}) is not open")

    def _wait_until(self, deadline: float) -> bool:
        """Pump once, waiting at most until ``deadline``; note a silence if nothing came."""
        remaining = deadline - time.monotonic()
        got = self._pump(max(0.0, remaining))
        if not got and self.monitor is not None:
            self.monitor.silence(time.monotonic())
        return got

    def _on_telemetry(
        self,
        seq_raw: int,
        time_raw: int,
        enc: tuple[int, int],
        force_mn: int,
        words: BoardWords,
        cmd_seq: int,
        cmd_lag: int,
        rx_bad: int | None,
    ) -> None:
        """One telemetry sample as received: supervise it, interpret the board's words, queue it for
        :meth:`read_sample`."""
        mon = self.monitor
        if mon is None:
            return
        now = time.monotonic()
        got = mon.accept(seq_raw, time_raw, now)
        if got is None:
            return
        seq32, t_s = got
        self._newest = seq32
        if rx_bad is not None:
            mon.board_rx_bad(rx_bad)
        sent = self._cmd_sent.pop(cmd_seq, None)
        if sent is not None:
            self._rtt.append(now - sent)
        if words.status & p.Status.ENABLED and cmd_lag > 1:
            self._counters["late_commands"] += 1
        self._last_status, self._last_faults = words.status, words.faults
        hal, problem = map_status(words)
        if problem is not None:
            self._counters["protocol_faults"] += 1
            hal |= int(Status.PROTOCOL_FAULT)
        if self._protocol_fault is not None:
            hal |= int(Status.PROTOCOL_FAULT)
        if mon.fault is not None:
            hal |= int(Status.LINK_FAULT)
        if hal & Status.LINK_FAULT or (self._running and hal & _HAL_FAULTS):
            self._guard_output(seq_raw)
        sample = BoardSample(seq32, t_s, enc, hal, Units.millinewton_to_newton(force_mn))
        self._pending.append(_Queued(sample, seq_raw, cmd_seq, words, problem))

    def _guard_output(self, answers: int) -> None:
        """The driver's own safe reaction to a fault: zero force and disable at once, before the
        loop has even read the sample (the loop then stops on it)."""
        if self._want_enabled:
            self._want_enabled = self._running = False
            self._counters["driver_disables"] += 1
            self._send_force(0, answers, False)

    def _on_fault_report(self, faults: int, undefined: dict[str, int]) -> None:
        """A FAULT frame: undefined bits latch a protocol fault; a disabling fault while running
        disables at once."""
        self._counters["fault_reports"] += 1
        if undefined:
            words = ", ".join(f"{name} {bits:#06x}" for name, bits in undefined.items())
            self.latch_protocol_fault(
                f"a FAULT frame with undefined bits ({words}; faults {fault_names(faults)})"
            )
        elif faults & p.DISABLING_FAULTS and self._running:
            self._guard_output(self._answers)

    def latch_protocol_fault(self, reason: str) -> None:
        """The board sent something the host cannot interpret: every following sample carries
        PROTOCOL_FAULT until :meth:`enable` (an explicit re-enable), and the output is guarded
        now."""
        if self._protocol_fault is None:
            self._protocol_fault = reason
            self._counters["protocol_faults"] += 1
        self._guard_output(self._answers)

    def _take(self) -> BoardSample:
        item = self._pending.popleft()
        self._answers = item.seq_raw
        self._read_words, self._read_problem = item.words, item.problem
        return item.sample

    def _next(self, deadline: float) -> _Queued | None:
        """Pop the next queued sample with its raw seq and echoed cmd_seq, waiting until
        ``deadline``."""
        while not self._pending:
            if time.monotonic() >= deadline:
                return None
            self._wait_until(deadline)
        return self._pending.popleft()

    # ---- Board interface ---------------------------------------------------------------------

    def open(self) -> BoardInfo:
        """Connect, handshake, configure and wait for the first sample; the amplifier is
        disabled."""
        if self._open:
            raise BoardInitError(f"the {self.LINK} board ({self.where}) is already open")
        self._dead = None
        self._connect()
        try:
            self._open = True
            reply = self._hello()
            if reply.proto_major != p.PROTO_MAJOR:
                raise BoardInitError(
                    f"the board ({self.where}) speaks wire protocol "
                    f"{reply.proto_major}.{reply.proto_minor}, this "
                    f"driver {p.PROTO_MAJOR}.{p.PROTO_MINOR}: update the firmware or ecp-rt so "
                    "that the major versions match"
                )
            try:
                reply.check(self.LINK_CAP)
            except p.ProtocolError as e:
                raise BoardInitError(
                    f"the board ({self.where}) sent an implausible HELLO reply, not used: {e}"
                ) from None
            self.limits.check(reply, self.units)
            self.reply = reply
            self.monitor = LinkMonitor(
                self.SEQ_BITS, self.TIME_BITS, reply.sample_period_us, self.link_timeout_s
            )
            self._configure(self.limits.message())
            first = self._next(time.monotonic() + max(0.2, 20 * reply.sample_period_us / 1e6))
            if first is None:
                raise BoardInitError(
                    f"the board ({self.where}) answered the handshake but sends no telemetry"
                )
            self._continue_after(first.cmd_seq)
            self._pending.clear()
        except BaseException:
            self._open = False
            self._disconnect()
            raise
        fw = ".".join(str(v) for v in reply.fw_version)
        caps = "|".join(c.name for c in p.Caps if reply.caps & c and c.name) or "none"
        return BoardInfo(
            name=f"ECP-210 interface board on {self.where} ({self.LINK}; caps {caps}; "
            f"{reply.dac_bits}-bit DAC)",
            protocol_version=f"{reply.proto_major}.{reply.proto_minor}",
            firmware_version=fw,
            sample_rate_hz=reply.sample_rate_hz,
        )

    def close(self) -> None:
        """Zero force and disable (confirmed by a sample when the link still works), then
        disconnect."""
        if not self._open:
            return
        try:
            if self._dead is None and self.reply is not None:
                period = self.reply.sample_period_us / 1e6
                self._want_enabled = self._running = False
                for _ in range(3):
                    sent_at = self._newest
                    seq = self._send_force(0, self._answers, False)
                    if self._confirm({seq}, sent_at, time.monotonic() + 5 * period + 0.005):
                        break
        except BoardError:
            pass
        finally:
            self._open = False
            self._pending.clear()
            self._disconnect()

    def _confirm(self, mine: set[int], sent_at: int, deadline: float) -> bool:
        """Wait for a sample that consumed one of the commands ``mine`` and shows zero force,
        disabled."""
        while True:
            item = self._next(deadline)
            if item is None:
                return False
            sample, echo = item.sample, item.cmd_seq
            if (
                _after(sample.seq, sent_at)
                and echo in mine
                and not sample.status & _HAL_ENABLED
                and sample.applied_force_n == 0.0
            ):
                return True

    def enable(self) -> None:
        """Clear the board's latched faults and the driver's link fault, then enable (confirmed by a
        sample).

        Samples taken before the enabling command went out are skipped; if two samples after it
        still do not show it consumed (lost on the way), it is sent again (a fresh command, so the
        board's watchdog is fed). The confirming sample is returned by the next :meth:`read_sample`.
        """
        self._check()
        assert self.reply is not None and self.monitor is not None
        self.monitor.rearm()
        self._protocol_fault = None
        code, still = self._clear_faults()
        if code == p.AckCode.STILL_ACTIVE:
            raise BoardOperationError(
                f"cannot enable: the board's fault(s) {fault_names(still)} are still active "
                "(e-stop pressed, amplifier fault, limit-switch wiring or encoder range?)"
            )
        if code != p.AckCode.OK:
            raise BoardOperationError(
                f"cannot enable: the board refused CLEAR_FAULT ({code_name(code)})"
            )
        timeout = max(0.1, 20 * self.reply.sample_period_us / 1e6)
        deadline = time.monotonic() + timeout
        self._want_enabled = True
        sent_at = self._newest
        mine = {self._send_force(0, self._answers, True)}
        while True:
            item = self._next(deadline)
            if item is None:
                self.disable()
                raise BoardTimeout(
                    f"the board ({self.where}) did not enable within {timeout * 1e3:.0f} ms"
                )
            sample, seq_raw, echo = item.sample, item.seq_raw, item.cmd_seq
            if not _after(sample.seq, sent_at):
                continue  # taken before the command went out
            if echo in mine:
                if sample.status & _HAL_ENABLED:
                    self._pending.appendleft(item)
                    self._running = True
                    return
                self.disable()
                raise BoardOperationError(
                    f"the board refused to enable (faults {fault_names(self._last_faults)}, "
                    f"status 0x{self._last_status:x})"
                )
            if _after(sample.seq, sent_at + 2):
                sent_at = self._newest
                mine.add(self._send_force(0, seq_raw, True))

    def disable(self) -> None:
        """Command zero force and disable the amplifier (applied at the board's next tick)."""
        self._check()
        self._want_enabled = self._running = False
        self._send_force(0, self._answers, False)

    def zero_encoders(self, carts: int = ZERO_BOTH) -> None:
        """ZERO the selected carts' counts on the board (refused while enabled). Samples received
        before the board's ACK are dropped, so the next sample read counts from the new origin."""
        self._check()
        if self._want_enabled or self._last_status & _HAL_ENABLED:
            raise BoardOperationError(
                "cannot zero the encoders while the amplifier is enabled: disable first"
            )
        code = self._zero(carts & ZERO_BOTH)
        if code != p.AckCode.OK:
            raise BoardOperationError(f"the board ({self.where}) refused ZERO ({code_name(code)})")
        self._pending.clear()

    def read_sample(self, timeout_s: float) -> BoardSample | None:
        """The next TELEMETRY sample (in order, none skipped), or None if none arrived within
        ``timeout_s``."""
        self._check()
        if self._pending:
            return self._take()
        deadline = time.monotonic() + timeout_s
        while True:
            self._wait_until(deadline)
            if self._pending:
                return self._take()
            if time.monotonic() >= deadline:
                return None

    def write_force(self, force_n: float) -> None:
        """FORCE_COMMAND for the coming period: ``Units.safe_force`` clamps it, 0 N unless enabled.

        A host working off a backlog computes forces from samples older than the newest one already
        received; the board would apply only the last command before its next tick anyway, so while
        a newer sample is queued an enabling command is not sent (counted as
        ``commands_coalesced``): the one answering the newest sample follows at once. This keeps the
        link at one command per sample (the CAN frame budget). Disabling commands are always sent.
        """
        self._check()
        enable = self._want_enabled
        if enable and self._pending:
            self._counters["commands_coalesced"] += 1
            return
        force_mn = Units.newton_to_millinewton(self.units.safe_force(force_n)) if enable else 0
        self._send_force(force_mn, self._answers, enable)

    def estop(self) -> None:
        """Send ESTOP (the board zeroes the force and disables at once and latches ESTOP).

        A board that is not open has nothing enabled by us: nothing to do. Raises BoardError when
        the frame cannot be sent (then only the board's watchdog stops the motor).
        """
        self._want_enabled = self._running = False
        if not self._open:
            return
        if self._dead is not None:
            raise BoardOperationError(
                f"{self._dead}; ESTOP not sent (the board's watchdog stops the motor)"
            )
        self._send_estop()

    # ---- diagnostics ---------------------------------------------------------------------------

    def fault_detail(self) -> dict[str, Any]:
        """The board's words of the newest sample read and the driver's reasons (see
        :meth:`Board.fault_detail`)."""
        out: dict[str, Any] = {}
        if self._read_words is not None:
            out["board"] = self._read_words.as_dict()
        protocol = "; ".join(r for r in (self._read_problem, self._protocol_fault) if r)
        if protocol:
            out["protocol"] = protocol
        if self.monitor is not None and self.monitor.fault is not None:
            out["link"] = self.monitor.fault
        return out

    def link_stats(self) -> dict[str, Any]:
        """Every link counter by name (for the run log): samples, gaps, bad frames by reason, round
        trips, ..."""
        out: dict[str, Any] = dict(self._counters)
        mon = self.monitor
        if mon is not None:
            out.update(mon.counters)
            out["max_silence_ms"] = mon.max_silence_s * 1e3
            out["link_fault"] = mon.fault
        rtt = sorted(self._rtt)
        if rtt:
            out["round_trip_p50_us"] = rtt[len(rtt) // 2] * 1e6
            out["round_trip_p99_us"] = rtt[min(len(rtt) - 1, int(0.99 * len(rtt)))] * 1e6
        out["board_faults"] = fault_names(self._last_faults)
        out["protocol_fault"] = self._protocol_fault
        out["dead"] = self._dead
        return out

    def _note_command(self, seq: int) -> None:
        """Remember when command ``seq`` went out (for the round trip and the echo check)."""
        self._counters["commands_sent"] += 1
        sent = self._cmd_sent
        if len(sent) > 256:
            sent.clear()
        sent[seq] = time.monotonic()
