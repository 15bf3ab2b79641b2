"""The control loop: one fixed-rate cycle per board sample, safety checks, timing, logging.

Per tick::

    sample = board.read_sample()  # blocks until the board's next sample: its clock paces the loop
    safety checks                 # fault bits, amplifier dropped, bad or implausible positions,
                                  # travel
    out = controller.step(y1, y2)
    NaN guard                     # a non-finite force never reaches the board
    board.write_force(out.tau)
    log the sample                # one /sample message per tick, off the hot path (a SampleLog)

Timing. Tick ``k`` (the ``k``-th board sample since the first, by sequence number) is due at the
absolute deadline ``t0 + k * period``; nothing ever sleeps "one period", so waits and compute
times never accumulate into drift. ``t0`` is the host time of the first sample, lowered whenever a
sample is seen earlier than its deadline (``t0 = min_k(t_k - k period)``), so it converges to the
earliest delivery the board and host achieve; and raised when every sample of a quarter second
was late, by at most 200 ppm of the elapsed time, so that a board whose crystal runs slower than the
host's clock does not look ever later (a loop that cannot keep up falls behind far faster than
that, and is still seen). With a simulated board on the host's clock neither correction moves
the grid after the first samples. *Lateness* is the host time the sample was taken into
processing minus its deadline; *compute* is the time from there to the completed ``write_force``.
A tick *misses its deadline* (an overrun) when its force is written after the next sample's
deadline; ``max_consecutive_overruns`` misses in a row stop the run.

Clocks (:mod:`ecp_rt.hal.clock`): the host's monotonic clock for a real-time run, a virtual one
that only moves when a board waits on it for a ``--fast`` run. The loop code is the same for both.

Stopping. Every way out of :meth:`ControlLoop.run` (end of the duration, a stop request or signal,
a safety stop, a lost link, an exception) commands zero force, disables the amplifier, logs a final
sample read back from the disabled board and a ``shutdown`` event with the reason. A signal handler
only stores the signal number in a :class:`StopFlag`; the loop polls it once per tick.
"""

from __future__ import annotations

import gc
import math
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

from ecp_rt.config import RigConfig
from ecp_rt.hal.board import Board, BoardError, BoardSample, Status
from ecp_rt.hal.clock import Clock
from ecp_rt.runtime.commands import LoopCommands
from ecp_rt.runtime.events import EventKind
from ecp_rt.runtime.sample import Sample, SampleLog
from ecp_rt.runtime.stats import LatencyHistogram
from ecp_rt.runtime.stop import SAFETY_STOPS, StopFlag, StopKind, StopReason

if TYPE_CHECKING:
    from ecp_rt.control.controllers import Controller, ControlOutput

_U32 = 0xFFFFFFFF
_NAN = math.nan
_NAN2 = (_NAN, _NAN)
_NAN5 = (_NAN, _NAN, _NAN, _NAN, _NAN)
# 1 us bins up to 100 ms; longer values land in the last bin (the maximum is exact)
_HIST_BINS = 100_000
_LOG_BACKLOG_HIGH = 2000  # --fast: wait for the log writer above this many queued samples ...
_LOG_BACKLOG_LOW = 200  # ... until it is down to this many
_DRIFT_WINDOW_S = 0.25  # the deadline grid follows a slower board clock, window by window ...
_DRIFT_MAX = 200e-6  # ... by at most this fraction of the elapsed time (crystals: tens of ppm)
# samples read back at shutdown, at most, until the board reports disabled
_FINAL_READS_MAX = 10_000


# ---- settings and results ---------------------------------------------------------------------


@dataclass(frozen=True)
class LoopSettings:
    """What the loop takes from the configuration (sections loop, safety, board, setpoint)."""

    rate_hz: float
    max_consecutive_overruns: int
    travel_min_m: float
    travel_max_m: float
    max_step_m: float
    link_timeout_s: float
    qdo: float
    duration_s: float | None = None
    enable_grace_s: float = 0.1  # the board must report ENABLED within this time after enable()

    @classmethod
    def from_config(cls, cfg: RigConfig, duration_s: float | None = None) -> LoopSettings:
        """Settings of ``cfg``; ``duration_s=None`` runs until stopped."""
        lp, sf = cfg.loop, cfg.safety
        return cls(
            rate_hz=cfg.rate_hz,
            max_consecutive_overruns=lp.max_consecutive_overruns,
            travel_min_m=sf.travel_min_m,
            travel_max_m=sf.travel_max_m,
            max_step_m=sf.max_step_m,
            link_timeout_s=cfg.board.link_timeout_s,
            qdo=cfg.qdo,
            duration_s=duration_s,
            enable_grace_s=lp.enable_grace_s,
        )


@dataclass
class LoopResult:
    """Outcome and timing statistics of a run (times in microseconds)."""

    stop: StopReason
    samples: int  # samples processed and logged: control ticks + a stop tick + the final sample
    control_ticks: int  # ticks that ran the controller and wrote its force
    overruns: int
    seq_gaps: int
    lateness_us: dict[str, float]
    compute_us: dict[str, float]
    final_error_m: float | None  # |q2 - qdo| at the last control tick
    board_disabled: bool  # the board's last sample confirmed: amplifier disabled, zero force
    board_time_s: float  # board time covered by the control ticks (ticks x period)
    wall_s: float  # host wall-clock time of the cycle
    log_waits: int = 0  # times a --fast run waited for the log writer

    @classmethod
    def never_ran(cls, stop: StopReason) -> LoopResult:
        """The result of a run stopped before its loop began (the board untouched)."""
        nan = {"p50": _NAN, "p99": _NAN, "max": _NAN}
        return cls(stop, 0, 0, 0, 0, dict(nan), dict(nan), None, False, 0.0, 0.0)


class LoopStatus(NamedTuple):
    """What the loop reports every few ticks to :data:`StatusCallback` (units in the names)."""

    control_ticks: int
    t_board_s: float
    cart2_error_m: float  # q2 - qdo
    force_n: float  # the force sent to the board
    max_lateness_us: float  # the largest lateness since the last report
    overruns: int


StatusCallback = Callable[[LoopStatus], None]
"""Called every few ticks with a :class:`LoopStatus`."""


# ---- the loop ---------------------------------------------------------------------------------


def catch_up(
    step: Callable[[float, float], ControlOutput], missed: int, y1: float, y2: float
) -> None:
    """Samples lost on the link: the controller steps once for each missed period on the last
    measurement (held), its outputs discarded, so that its own time (the soft start, the
    reference, an experiment's moves) stays on the board's clock. The loop and replay both do
    this, so replay stays exact."""
    for _ in range(missed):
        step(y1, y2)


def guard_force(tau: float) -> float:
    """The force that may go to the board: ``tau`` if finite, else 0 (the loop then stops)."""
    return tau if tau - tau == 0.0 else 0.0


class ControlLoop:
    """Runs ``controller`` against an open ``board`` until a stop condition (module docstring).

    Args:
        board: an opened board (the loop enables it and leaves it disabled; the caller closes it).
        controller: ``step(y1, y2) -> ControlOutput`` at the board's sample rate.
        settings: rates, limits and timeouts (:meth:`LoopSettings.from_config`).
        clock: the time base (the one the board's sample clock runs on for a simulated board).
        logger: where every sample and event goes (None: no log).
        stop_flag: polled once per tick; install ``stop_flag.on_signal`` as the signal handler.
        on_status: called about every 50th of a second of loop time (see :data:`StatusCallback`).
        commands: changes queued from other threads
        (:class:`~ecp_rt.runtime.commands.LoopCommands`), applied just before the controller step
        of the next good sample, each logged. wait_for_log: never drop log samples: wait (wall
        time) when the writer falls behind. For virtual-clock runs, where waiting costs nothing; a
        real-time run never waits on the log.
    """

    def __init__(
        self,
        board: Board,
        controller: Controller,
        settings: LoopSettings,
        *,
        clock: Clock,
        logger: SampleLog | None = None,
        stop_flag: StopFlag | None = None,
        on_status: StatusCallback | None = None,
        wait_for_log: bool = False,
        commands: LoopCommands | None = None,
    ) -> None:
        self.board = board
        self.commands = commands if commands is not None else LoopCommands()
        self.controller = controller
        self.settings = settings
        self.clock = clock
        self.logger = logger
        self.stop_flag = stop_flag if stop_flag is not None else StopFlag()
        self.on_status = on_status
        self.wait_for_log = wait_for_log and logger is not None
        self.period = 1.0 / settings.rate_hz
        self._reset_counters()

    def _reset_counters(self) -> None:
        self.lateness = LatencyHistogram(_HIST_BINS)
        self.compute = LatencyHistogram(_HIST_BINS)
        self.samples = 0
        self.control_ticks = 0
        self.overruns = 0
        self.seq_gaps = 0
        self.log_waits = 0
        self.board_time_s = 0.0
        self.last_error_m: float | None = None
        self._t0: float | None = None
        self._seq0 = 0
        self._last_k = -1
        self._logged = 0
        self._win_len = max(1, round(_DRIFT_WINDOW_S * self.settings.rate_hz))
        self._win_n = 0
        self._win_min = math.inf
        self._fault_detail: dict[str, Any] = {}

    # ---- public ------------------------------------------------------------------------------

    def run(self) -> LoopResult:
        """Enable the board, cycle until a stop condition, then shut down safely (always)."""
        self._reset_counters()
        # Objects made during set-up are never collected: garbage-collector passes stay short.
        gc.collect()
        gc.freeze()
        wall0 = time.perf_counter()
        reason: StopReason | None = None
        try:
            reason = self._start()
            if reason is None:
                reason = self._cycle()
        except KeyboardInterrupt:
            reason = StopReason(
                StopKind.SIGNAL, "SIGINT received (KeyboardInterrupt)", signum=int(signal.SIGINT)
            )
        except BoardError as e:  # the link failed: a stop like any other, with its summary
            reason = StopReason(StopKind.LINK, str(e))
        except BaseException as e:
            reason = StopReason(StopKind.ERROR, f"{type(e).__name__}: {e}")
            raise
        finally:
            wall = time.perf_counter() - wall0
            assert reason is not None
            disabled = self._shutdown(reason)
            gc.unfreeze()
            self.result = LoopResult(
                stop=reason,
                samples=self.samples,
                control_ticks=self.control_ticks,
                overruns=self.overruns,
                seq_gaps=self.seq_gaps,
                lateness_us=self.lateness.summary(),
                compute_us=self.compute.summary(),
                final_error_m=self.last_error_m,
                board_disabled=disabled,
                board_time_s=self.board_time_s,
                wall_s=wall,
                log_waits=self.log_waits,
            )
        return self.result

    # ---- start and stop ------------------------------------------------------------------------

    def _start(self) -> StopReason | None:
        board = self.board
        stale = 0
        while board.read_sample(0.0) is not None:  # samples that queued up before the run: not ours
            stale += 1
        reason = self.stop_flag.reason()
        if reason is not None:
            return reason
        board.enable()
        self._event(
            EventKind.ENABLE, {"stale_samples_discarded": stale, "rate_hz": self.settings.rate_hz}
        )
        return None

    def _shutdown(self, reason: StopReason) -> bool:
        """Zero force and disable (each step guarded: this must not fail), log the outcome."""
        board = self.board
        problems: list[str] = []
        steps: tuple[tuple[str, Callable[[], None]], ...] = (
            ("write_force(0)", lambda: board.write_force(0.0)),
            ("disable", board.disable),
        )
        for name, action in steps:
            try:
                action()
            except Exception as e:
                problems.append(f"{name}: {type(e).__name__}: {e}")
        if problems:
            try:
                board.estop()
            except Exception as e:
                problems.append(f"estop: {type(e).__name__}: {e}")
        if reason.kind in SAFETY_STOPS or reason.kind in (StopKind.LINK, StopKind.ERROR):
            self._event(
                EventKind.FAULT,
                {"kind": reason.kind.value, "message": reason.message, **self._fault_detail},
            )
        self._event(EventKind.DISABLE, {"problems": problems})
        # Read back until the board reports the disabled state: samples queued before the disable
        # (a loop that fell behind) come first; each is logged, so seq stays contiguous.
        final: BoardSample | None = None
        disabled = False
        clock = self.clock
        give_up = clock.now() + self.settings.link_timeout_s
        for _ in range(_FINAL_READS_MAX):
            try:
                s = board.read_sample(max(0.0, give_up - clock.now()))
            except Exception as e:
                problems.append(f"read_sample: {type(e).__name__}: {e}")
                break
            if s is None:
                break
            final = s
            t = clock.now()
            self._log_idle(s, t, self._lateness_of(s, t), board.units.counts_to_m(s.counts))
            if not s.status & Status.ENABLED and s.applied_force_n == 0.0:
                disabled = True
                break
        if final is None:
            problems.append(
                "no sample from the board after disabling: disabled state not confirmed"
            )
        try:
            stats = board.link_stats()
        except Exception as e:
            problems.append(f"link_stats: {type(e).__name__}: {e}")
            stats = {}
        if stats:
            self._event(EventKind.LINK_STATS, stats)
        self._event(
            EventKind.SHUTDOWN,
            {
                "reason": str(reason),
                "kind": reason.kind.value,
                "message": reason.message,
                "signal": reason.signum,
                "control_ticks": self.control_ticks,
                "samples": self.samples,
                "overruns": self.overruns,
                "board_disabled": disabled,
                "final_status": None if final is None else final.status,
                "final_status_bits": None if final is None else _bit_names(final.status),
                "problems": problems,
            },
        )
        return disabled

    # ---- the cycle -----------------------------------------------------------------------------

    def _cycle(self) -> StopReason:
        board, st = self.board, self.settings
        read, write, step = board.read_sample, board.write_force, self.controller.step
        to_m = board.units.counts_to_m
        now, perf = self.clock.now, time.perf_counter
        logger = self.logger
        log = logger.log_sample if logger is not None else None
        flag = self.stop_flag
        changes = self.commands.pending
        period, timeout = self.period, st.link_timeout_s
        fault_mask, enabled_bit = int(Status.faults()), int(Status.ENABLED)
        link_bit, switch_bit, travel_bit = (
            int(Status.LINK_FAULT),
            int(Status.LIMIT_SWITCH),
            int(Status.TRAVEL_LIMIT),
        )
        enable_grace = max(1, round(st.enable_grace_s * st.rate_hz))
        tmin, tmax, max_step, qdo = st.travel_min_m, st.travel_max_m, st.max_step_m, st.qdo
        max_consec = st.max_consecutive_overruns
        n_max = -1 if st.duration_s is None else max(1, round(st.duration_s * st.rate_hz))
        lat_bins, cmp_bins = self.lateness.bins, self.compute.bins
        lat_max = cmp_max = 0.0
        housekeeping = max(1, round(st.rate_hz / 50.0))
        countdown = housekeeping
        window_late = 0.0
        ticks = overruns = consec = 0
        seen_enabled = False
        prev1 = prev2 = _NAN
        prev_seq = 0
        max_gap = max(1, round(timeout * st.rate_hz))  # more lost samples than a link timeout
        q2 = tau = t = late = 0.0
        # the sample in hand until it is logged (an exception logs it)
        pending: BoardSample | None = None
        try:
            while True:
                if flag.value is not None:
                    return flag.reason()  # type: ignore[return-value]
                if ticks == n_max:
                    return StopReason(
                        StopKind.DURATION,
                        f"duration of {st.duration_s:g} s reached ({ticks} ticks)",
                    )
                s = read(timeout)
                t = now()
                p0 = perf()
                if s is None:
                    return StopReason(
                        StopKind.LINK,
                        f"no sample from the board for {timeout * 1e3:g} ms (link lost)",
                    )
                pending = s
                late = self._lateness_of(s, t)
                status = s.status
                q1, q2 = to_m(s.counts)
                # ---- safety checks: nothing below runs the controller on a bad sample
                problem = None
                if status & fault_mask:
                    problem = self._fault_stop(status & fault_mask, link_bit)
                elif status & switch_bit:
                    problem = StopReason(
                        StopKind.TRAVEL,
                        f"a limit switch is active (status 0x{status:x}): a cart is at an end of "
                        "travel",
                    )
                elif status & enabled_bit:
                    seen_enabled = True
                elif seen_enabled:
                    problem = StopReason(
                        StopKind.FAULT, f"the board disabled the amplifier (status 0x{status:x})"
                    )
                elif ticks >= enable_grace:
                    problem = StopReason(
                        StopKind.FAULT,
                        "the board did not report the amplifier enabled within "
                        f"{st.enable_grace_s:g} s (loop.enable_grace_s; status 0x{status:x})",
                    )
                if problem is None:
                    if not (q1 - q1 == 0.0 and q2 - q2 == 0.0):
                        problem = StopReason(
                            StopKind.JUMP,
                            f"non-finite position {q1!r}, {q2!r} m (counts {s.counts})",
                        )
                    elif abs(q1 - prev1) > max_step or abs(q2 - prev2) > max_step:
                        problem = StopReason(
                            StopKind.JUMP,
                            f"implausible encoder jump: cart 1 {prev1:+.6f} -> {q1:+.6f} m, cart 2 "
                            f"{prev2:+.6f} -> {q2:+.6f} m "
                            f"in one sample (safety.max_step_m = {max_step:g} m)",
                        )
                    elif not (tmin <= q1 <= tmax and tmin <= q2 <= tmax):
                        problem = StopReason(
                            StopKind.TRAVEL,
                            f"cart position outside the travel [{tmin:g}, {tmax:g}] m: cart 1 "
                            f"{q1:+.6f} m, cart 2 {q2:+.6f} m",
                        )
                    elif status & travel_bit:
                        problem = StopReason(
                            StopKind.TRAVEL,
                            "the board reports a cart at or past a travel limit (status "
                            f"0x{status:x}): cart 1 {q1:+.6f} m, cart 2 {q2:+.6f} m",
                        )
                if problem is not None:
                    pending = None
                    write(0.0)
                    self._log_idle(s, t, late, (q1, q2))
                    return problem
                # ---- control
                if changes:  # queued from another thread: applied at this cycle boundary
                    self.commands.apply_all(self.controller, self._event, s.seq)
                if ticks and s.seq - prev_seq > 1:  # samples lost on the link
                    missed = s.seq - prev_seq - 1
                    if missed > max_gap:
                        pending = None
                        write(0.0)
                        self._log_idle(s, t, late, (q1, q2))
                        return StopReason(
                            StopKind.LINK,
                            f"{missed} samples lost on the link at once (seq {prev_seq} -> "
                            f"{s.seq}), more than board.link_timeout_s = {timeout:g} s holds",
                        )
                    catch_up(step, missed, prev1, prev2)
                out = step(q1, q2)
                tau = out.tau
                finite = tau - tau == 0.0  # neither NaN nor infinite
                applied = tau if finite else 0.0  # a non-finite force never reaches the board
                write(applied)
                done = now()
                cmp_us = (perf() - p0) * 1e6
                late_us = late * 1e6
                if log is not None:
                    log(
                        Sample(
                            t,
                            s.t_board_s,
                            s.seq,
                            s.counts,
                            (q1, q2),
                            out.ref,
                            out.xi,
                            out.tau_d,
                            out.u,
                            out.tau_cmd,
                            applied,
                            late_us,
                            cmp_us,
                            status,
                        )
                    )
                pending = None
                ticks += 1
                if not finite:
                    return StopReason(
                        StopKind.NAN,
                        f"the controller returned a non-finite force {tau!r} N (tau_cmd "
                        f"{out.tau_cmd!r})",
                    )
                prev1, prev2, prev_seq = q1, q2, s.seq
                # ---- timing statistics and the overrun policy
                i = int(late_us)
                lat_bins[i if i < _HIST_BINS else _HIST_BINS] += 1
                i = int(cmp_us)
                cmp_bins[i if i < _HIST_BINS else _HIST_BINS] += 1
                if late_us > lat_max:
                    lat_max = late_us
                if cmp_us > cmp_max:
                    cmp_max = cmp_us
                if late_us > window_late:
                    window_late = late_us
                if done - (t - late) > period:
                    overruns += 1
                    consec += 1
                    self._event(
                        EventKind.OVERRUN,
                        {
                            "seq": s.seq,
                            "lateness_us": late_us,
                            "compute_us": cmp_us,
                            "consecutive": consec,
                            "period_us": period * 1e6,
                        },
                        t_host_s=done,
                    )
                    if consec >= max_consec:
                        return StopReason(
                            StopKind.OVERRUN,
                            f"{consec} consecutive deadline misses (loop.max_consecutive_overruns "
                            f"= {max_consec}; "
                            f"last: lateness {late_us:.0f} us + compute {cmp_us:.0f} us > period "
                            f"{period * 1e6:.0f} us)",
                        )
                else:
                    consec = 0
                countdown -= 1
                if countdown == 0:
                    countdown = housekeeping
                    if logger is not None:
                        self._logged = self.samples + ticks
                        if logger.error is not None:
                            return StopReason(
                                StopKind.LOG, f"writing the log failed: {logger.error}"
                            )
                        if self.wait_for_log and self._logged - logger.written > _LOG_BACKLOG_HIGH:
                            self._wait_for_writer()
                    if self.on_status is not None:
                        self.on_status(
                            LoopStatus(ticks, s.t_board_s, q2 - qdo, tau, window_late, overruns)
                        )
                        window_late = 0.0
        finally:
            if pending is not None:
                self._log_idle(pending, t, late, to_m(pending.counts))
            self.control_ticks = ticks
            self.samples += ticks
            self.overruns = overruns
            self.last_error_m = abs(q2 - qdo) if ticks else None
            self.board_time_s = ticks * period
            h = self.lateness
            h.n, h.max = sum(lat_bins), lat_max
            h = self.compute
            h.n, h.max = sum(cmp_bins), cmp_max

    def _fault_stop(self, bits: int, link_bit: int) -> StopReason:
        """The stop for a sample with fault bits: a link problem (LINK_FAULT) is a ``link`` stop, as
        a lost link is; anything else a ``fault`` stop. The driver's reasons come with the
        message."""
        try:
            detail = self.board.fault_detail()
        except Exception as e:
            detail = {"detail_error": f"{type(e).__name__}: {e}"}
        self._fault_detail = detail
        if bits & link_bit:
            return StopReason(
                StopKind.LINK, str(detail.get("link", "the driver latched a link fault"))
            )
        reason = f"board fault {_bit_names(bits)}"
        board = detail.get("board")
        if isinstance(board, dict):
            reason += f" (status {board['status_bits']}, faults {board['fault_bits']}"
            reason += f", inputs {board['input_bits']})" if board.get("inputs") is not None else ")"
        if "protocol" in detail:
            reason += (
                f": the board reported a state the host cannot interpret: {detail['protocol']}"
            )
        return StopReason(StopKind.FAULT, reason)

    def _lateness_of(self, s: BoardSample, t: float) -> float:
        """Lateness (s) of sample ``s`` processed at host time ``t``; keeps the deadline grid and
        seq gaps.

        Sample ``seq0 + j`` is due at ``t0 + (seq0 + j) * period`` (``j`` modulo 2**32 from the
        first sample's ``seq0``): the same form as a board's ``epoch + n * period``, so with a
        virtual clock the deadlines are exact to the bit.
        """
        period = self.period
        if self._t0 is None:
            self._seq0 = s.seq
            self._t0 = t - s.seq * period
        j = (s.seq - self._seq0) & _U32
        if j != self._last_k + 1:
            self.seq_gaps += 1
            self._event(
                EventKind.SEQ_GAP,
                {"expected": (self._seq0 + self._last_k + 1) & _U32, "got": s.seq},
                t_host_s=t,
            )
        self._last_k = j
        k = self._seq0 + j
        late = t - (self._t0 + k * period)
        if late < 0.0:
            self._t0 = t - k * period
            late = 0.0
        if late < self._win_min:
            self._win_min = late
        self._win_n += 1
        if self._win_n == self._win_len:  # a whole window late: the board's clock is slower
            if self._win_min > 0.0:
                self._t0 += min(self._win_min, _DRIFT_MAX * self._win_len * period)
            self._win_n, self._win_min = 0, math.inf
        return late

    def _log_idle(self, s: BoardSample, t: float, late: float, q: tuple[float, float]) -> None:
        """Log a sample on which the controller did not run (its fields NaN; the force written was
        0)."""
        self.samples += 1
        if self.logger is not None:
            self.logger.log_sample(
                Sample(
                    t,
                    s.t_board_s,
                    s.seq,
                    s.counts,
                    q,
                    _NAN2,
                    _NAN5,
                    _NAN,
                    _NAN,
                    _NAN,
                    0.0,
                    late * 1e6,
                    0.0,
                    s.status,
                )
            )

    def _event(self, kind: str, detail: dict[str, Any], t_host_s: float | None = None) -> None:
        if self.logger is not None:
            self.logger.log_event(
                kind, detail, t_host_s=self.clock.now() if t_host_s is None else t_host_s
            )

    def _wait_for_writer(self) -> None:
        """Let the log writer catch up (virtual-clock runs only: costs wall time, never samples)."""
        logger = self.logger
        assert logger is not None
        self.log_waits += 1
        while self._logged - logger.written > _LOG_BACKLOG_LOW and logger.error is None:
            time.sleep(0.001)


def _bit_names(bits: int) -> str:
    names = [b.name for b in Status if b & bits and b.name]
    return "|".join(names) if names else "0"
