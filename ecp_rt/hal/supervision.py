"""Supervision of a board's link: what the driver configures on the board and checks of its
HELLO reply (:class:`BoardLimits`), and the counters and fault policy of the link
(:class:`LinkMonitor`: bad frames, lost, duplicated and stale samples, silences; isolated errors
counted, a burst or a sustained rate latches a fault)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from ecp_rt import protocol as p
from ecp_rt.config import RigConfig
from ecp_rt.hal.board import BoardInitError, Units

__all__ = ["LINK_ERROR_BURST", "LINK_ERROR_LEAK", "BoardLimits", "LinkMonitor"]

# : Errors (bad frames, lost/duplicated/stale samples, frames the board rejected) tolerated in a
# burst.
LINK_ERROR_BURST = 10
# : One error is forgiven per this many good samples: a sustained error rate above 1/LEAK latches
# a fault.
LINK_ERROR_LEAK = 20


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
