"""What the serial and CAN drivers share: the protocol flows (link supervision in
:mod:`ecp_rt.hal.supervision`, the status words' policy in :mod:`ecp_rt.hal.status_words`).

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
import time
from collections import deque
from collections.abc import Callable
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
from ecp_rt.hal.status_words import BoardWords, code_name, fault_names, map_status
from ecp_rt.hal.supervision import BoardLimits, LinkMonitor

__all__ = ["LinkBoard"]


_HAL_ENABLED = int(Status.ENABLED)
_HAL_FAULTS = int(Status.faults())
_A = TypeVar("_A")  # the answer type of LinkBoard._exchange


class _Queued(NamedTuple):
    """A received sample waiting for :meth:`LinkBoard.read_sample`, with what the driver knows of
    it."""

    sample: BoardSample
    seq_raw: int  # the sample number as on the wire
    cmd_seq: int  # the command seq the board echoed
    words: BoardWords
    problem: str | None  # what in the words the host could not accept


def _after(seq: int, ref: int) -> bool:
    """Whether sample number ``seq`` comes after ``ref`` (32-bit numbers, modulo 2^32)."""
    return 0 < (seq - ref) & 0xFFFFFFFF < 0x80000000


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
