"""The real-time process of ``ecp-rt serve``: the board, the controller and the loop, nothing else.

It owns the board link from start to end: while idle it reads the board (amplifier disabled) and
reports the positions; a ``start`` command builds the experiment's controller and log (a log
writer process of its own, :func:`~ecp_rt.runtime.run.open_run_log`) and runs the
:class:`~ecp_rt.runtime.loop.ControlLoop`. Commands come from the service process over the
command ring (:mod:`ecp_rt.service.rt_link`), read without waiting after each idle read and at
the loop's status ticks; changes of a running experiment go through
:class:`~ecp_rt.runtime.commands.LoopCommands`, applied at the next cycle boundary. What the
service shows (the state, the positions, the live samples and events) goes back over the report
ring, never waiting inside the loop.

Ends: SIGINT or SIGTERM (also sent by the kernel when the service process dies:
``PR_SET_PDEATHSIG``), or the service's ``shutdown``, end the experiment as a signal does in
``ecp-rt run`` (zero force, amplifier disabled, the log closed), then close the board. A command
this code does not know stops the experiment (fail closed).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

from ecp_rt.config import RigConfig, load_config
from ecp_rt.control.trajectory import reference_from_spec
from ecp_rt.errors import EcpRtError, LogError
from ecp_rt.hal.board import Board, BoardError, BoardInfo, BoardSample, make_board
from ecp_rt.hal.clock import MonotonicClock
from ecp_rt.log.runlog import build_controller
from ecp_rt.runtime.commands import LoopCommands
from ecp_rt.runtime.loop import ControlLoop, LoopResult, LoopSettings, LoopStatus
from ecp_rt.runtime.ring import Ring, RingError
from ecp_rt.runtime.rt import RealtimeSetup, apply_realtime, signal_on_parent_death
from ecp_rt.runtime.run import (
    RunLog,
    RunRecord,
    default_log_path,
    open_run_log,
    run_record,
    sample_log,
    write_header,
)
from ecp_rt.runtime.sample import SampleLog
from ecp_rt.runtime.stop import SAFETY_STOPS, StopFlag, StopKind, StopReason
from ecp_rt.service.options import ServiceOptions
from ecp_rt.service.rt_link import (
    COMMAND_SCHEMA,
    REPORT_SCHEMA,
    CommandReader,
    Message,
    ReportSender,
)
from ecp_rt.service.telemetry import TelemetryTee, decimation_for, idle_sample

__all__ = ["FAULT", "IDLE", "RUNNING", "RealtimeArgs", "RealtimeSide", "run_realtime_side"]

_log = logging.getLogger(__name__)
IDLE, RUNNING, FAULT = "idle", "running", "fault"
IDLE_READ_TIMEOUT_S = 0.1
FIRST_SAMPLE_TIMEOUT_S = 2.0
SNAPSHOT_EVERY_S = 0.05  # while idle, the positions go to the service this often
REPORT_TIMEOUT_S = 5.0  # a state report waits this long for room in the report ring


@dataclass(frozen=True)
class RealtimeArgs:
    """What the service process gives the real-time process it starts."""

    options: ServiceOptions
    command_ring: str
    report_ring: str
    parent_pid: int


class RealtimeSide:
    """The real-time process's work: :meth:`serve` until a signal or ``shutdown``."""

    def __init__(
        self, options: ServiceOptions, commands: CommandReader, reports: ReportSender
    ) -> None:
        self.options = options
        self.cfg: RigConfig = load_config(options.config)
        self.stop = StopFlag()
        self.realtime: RealtimeSetup | None = None
        self._commands, self._reports = commands, reports
        self._clock = MonotonicClock()
        self._board: Board | None = None
        self._board_info: BoardInfo | None = None
        self._run_flag: StopFlag | None = None
        self._loop_commands = LoopCommands()
        self._pending: dict[str, Any] | None = None  # a start to run
        self._estop = False
        self._estop_source = "the control socket"
        self._decimation = decimation_for(self.cfg.rate_hz, options.telemetry_hz)
        self._idle_n = 0
        self._snapshot_at = 0.0
        self._log_path: str | None = None

    # ---- the process's life -------------------------------------------------------------------

    def serve(self) -> None:
        """Open the board (its error is raised), report ``ready``, then read it while idle and run
        experiments as they are started, until stopped; the board is closed on every way out."""
        try:
            self._open_board()
            info = self._board_info
            assert info is not None
            ready = {"board": info.name, "firmware": info.firmware_version, "loop_pid": os.getpid()}
            self._reports.report("ready", {**ready, **self._first_sample()}, REPORT_TIMEOUT_S)
            while self.stop.value is None:
                self._take(self._commands.poll())
                if self._pending is not None:
                    self._run_experiment(self._pending)
                else:
                    self._idle_read()
        finally:
            self._close_board()  # zero force and disabled

    def on_signal(self, signum: int, frame: object = None) -> None:
        """SIGTERM, SIGINT: end the experiment safely, then the process."""
        self.stop.on_signal(signum)
        flag = self._run_flag
        if flag is not None:
            flag.on_signal(signum)

    def _open_board(self) -> None:
        o = self.options
        sim = {"clock": self._clock} if o.backend == "sim" else {}  # its samples on our clock
        board = make_board(o.backend, self.cfg, o.port, **sim)
        info = board.open()
        self._board, self._board_info = board, info

    def _first_sample(self) -> dict[str, Any]:
        """The positions of the board's first sample (a :class:`BoardError` if none comes within
        :data:`FIRST_SAMPLE_TIMEOUT_S`): ready means samples come."""
        board = self._board
        assert board is not None
        s = board.read_sample(FIRST_SAMPLE_TIMEOUT_S)
        if s is None:
            raise BoardError(
                f"the board opened but sent no sample within {FIRST_SAMPLE_TIMEOUT_S:g} s"
            )
        return _snapshot_of(s, board.units.counts_to_m(s.counts))

    def _close_board(self) -> None:
        if self._board is not None:
            self._board.close()
            self._board = None

    # ---- commands -----------------------------------------------------------------------------

    def _take(self, messages: list[Message]) -> None:
        for name, args in messages:
            getattr(self, f"_on_{name}")(args)  # rt_link accepts only names with a handler

    def _on_start(self, args: dict[str, Any]) -> None:
        if self._run_flag is not None or self._pending is not None:
            raise RingError("a start arrived while an experiment runs")
        self._pending = args

    def _on_stop(self, args: dict[str, Any]) -> None:
        flag = self._run_flag
        if flag is not None:  # else the experiment has just ended by itself
            flag.request(StopReason(StopKind.REQUEST, f"stop requested over {args['source']}"))

    def _on_estop(self, args: dict[str, Any]) -> None:
        self._estop_source = source = str(args["source"])
        flag = self._run_flag
        if flag is not None:
            self._estop = True
            flag.request(StopReason(StopKind.REQUEST, f"e-stop requested over {source}"))
            return
        self._pending = None
        if self._board is not None:
            self._board.estop()
        self._latch(f"e-stop requested over {source}; clear to go on")

    def _on_change(self, args: dict[str, Any]) -> None:
        if self._run_flag is None:
            _log.warning(
                "a %s change arrived after the experiment ended: not applied", args["kind"]
            )
            return
        self._loop_commands.put(args["kind"], args["detail"], args["change"])

    def _on_clear(self, args: dict[str, Any]) -> None:
        if self._run_flag is not None:  # the service clears only a fault: a bug, fail closed
            raise RingError("a clear arrived while an experiment runs")
        try:  # a lost board is opened again; an open one's latched bits clear at the next enable
            if self._board is None:
                self._open_board()
        except (EcpRtError, OSError) as e:
            self._latch(f"clear failed: the board cannot be reopened: {e}")
            return
        self._report_state(IDLE, None)

    def _on_shutdown(self, args: dict[str, Any]) -> None:
        self.on_signal(int(args["signum"]))

    # ---- what the service is told ------------------------------------------------------------

    def _report_state(self, state: str, fault: str | None, **extra: Any) -> None:
        sent = self._reports.report(
            "state", {"state": state, "fault": fault, **extra}, REPORT_TIMEOUT_S
        )
        if not sent:
            _log.error("the service took no state report for %g s: it is lost", REPORT_TIMEOUT_S)

    def _latch(self, reason: str) -> None:
        _log.error("fault: %s", reason)
        self._report_state(FAULT, reason)

    def _idle_read(self) -> None:
        board = self._board
        if board is None:  # the link was lost: wait for clear
            time.sleep(IDLE_READ_TIMEOUT_S)
            return
        try:
            s = board.read_sample(IDLE_READ_TIMEOUT_S)
        except (BoardError, OSError) as e:
            self._close_board()
            self._latch(f"the board link failed while idle: {e}")
            return
        if s is None:
            self._close_board()
            self._latch("no sample from the board while idle (link lost)")
            return
        q = board.units.counts_to_m(s.counts)
        now = self._clock.now()
        self._idle_n += 1
        if self._idle_n >= self._decimation:
            self._idle_n = 0
            self._reports.sample(idle_sample(s, now, q))
        if now - self._snapshot_at >= SNAPSHOT_EVERY_S:
            self._snapshot_at = now
            self._reports.report("snapshot", _snapshot_of(s, q))

    def _on_loop_status(self, status: LoopStatus) -> None:
        """The loop's status tick: the service's commands, and the figures it shows."""
        try:
            self._take(self._commands.poll())
        except (RingError, AttributeError, KeyError, TypeError) as e:
            flag = self._run_flag
            assert flag is not None
            flag.request(StopReason(StopKind.ERROR, f"a command this code cannot apply: {e}"))
        self._reports.report(
            "snapshot",
            {
                "control_ticks": status.control_ticks,
                "t_board_s": status.t_board_s,
                "error_m": status.cart2_error_m,
                "force_n": status.force_n,
                "lateness_us": status.max_lateness_us,
                "overruns": status.overruns,
            },
        )

    # ---- an experiment ------------------------------------------------------------------------

    def _run_experiment(self, start: dict[str, Any]) -> None:
        cfg: RigConfig = start["cfg"]
        board = self._board
        assert board is not None
        flag = StopFlag()
        if self.stop.value is not None:  # a signal came while the start was pending
            flag.value = self.stop.value
        self._run_flag, self._estop, self._pending = flag, False, None
        self._loop_commands = LoopCommands()
        writer: RunLog | None = None
        result: LoopResult | None = None
        problem: str | None = None
        try:
            controller, design = build_controller(start["controller"], cfg)
            reference = (
                None if start["reference"] is None else reference_from_spec(start["reference"])
            )
            if reference is not None:
                controller.set_reference(reference)
            writer = self._open_log(cfg)
            logger = sample_log(writer)
            self._decimation = decimation_for(cfg.rate_hz, self.options.telemetry_hz)
            sink: SampleLog = TelemetryTee(logger, [self._reports], self._decimation)
            write_header(logger, cfg, controller, design, reference)
            record = RunRecord(
                backend=self.options.backend,
                controller=controller.name,
                mode="serve",
                duration_s=start["duration_s"],
                command_line=json.dumps(start["request"]),
            )
            info = self._board_info
            assert info is not None  # the board is open
            logger.write_metadata("run", run_record(record, cfg, info, self.realtime))
            loop = ControlLoop(
                board,
                controller,
                LoopSettings.from_config(cfg, start["duration_s"]),
                clock=self._clock,
                logger=sink,
                stop_flag=flag,
                on_status=self._on_loop_status,
                commands=self._loop_commands,
            )
            self._report_state(RUNNING, None, log_path=self._log_path)
            n, name = start["experiment"], controller.name
            _log.info("experiment %d running: %s, log %s", n, name, self._log_path)
            result = loop.run()
            if self._estop:  # the loop has stopped and disabled; the board latches its e-stop too
                board.estop()
        except EcpRtError as e:
            problem = f"the experiment could not start: {e}"
        except Exception as e:  # a bug: the loop has shut down safely; the service stays up
            _log.exception("internal error in the experiment (the loop shut down safely)")
            problem = f"internal error in the experiment: {type(e).__name__}: {e}"
        finally:
            log = _close_log(writer)
            self._run_flag = None
        self._finish(start["experiment"], result, problem, log)

    def _open_log(self, cfg: RigConfig) -> RunLog:
        """The experiment's log, written by a process of its own (:func:`open_run_log`)."""
        directory = self.options.log_dir
        directory.mkdir(parents=True, exist_ok=True)
        path = default_log_path(f"serve-{self.options.backend}", directory)
        self._log_path = str(path)
        return open_run_log(path, cfg, self._clock)

    def _finish(
        self, experiment: int, result: LoopResult | None, problem: str | None, log: dict[str, Any]
    ) -> None:
        summary: dict[str, Any] = {
            "log_path": self._log_path,
            "error": problem,
            "loop_python_threads": threading.active_count(),  # 1: no GIL to wait for
            **log,
        }
        fault = problem
        if result is not None:
            stop = result.stop
            summary.update(
                stop_kind=stop.kind.value,
                stop_reason=str(stop),
                control_ticks=result.control_ticks,
                overruns=result.overruns,
                board_disabled=result.board_disabled,
                lateness_us=result.lateness_us,
            )
            if self._estop:
                fault = f"e-stop requested over {self._estop_source}; clear to go on"
            elif stop.kind in SAFETY_STOPS or stop.kind in (StopKind.LINK, StopKind.ERROR):
                fault = f"the experiment ended with a safety stop: {stop}"
            if stop.kind == StopKind.LINK:
                self._close_board()
        end = summary.get("stop_reason") or problem
        _log.log(
            logging.ERROR if fault else logging.INFO, "experiment %d ended: %s", experiment, end
        )
        if fault:
            _log.error("fault latched until clear: %s", fault)
        self._report_state(FAULT if fault else IDLE, fault, last_result=summary)


def _snapshot_of(s: BoardSample, q: tuple[float, float]) -> dict[str, Any]:
    """What ``status`` shows of an idle sample (positions ``q``, m)."""
    return {"seq": s.seq, "counts": list(s.counts), "q_m": list(q), "status_bits": s.status}


def _close_log(writer: RunLog | None) -> dict[str, Any]:
    """Finish the experiment's log; what it wrote, and its error (a failed log is reported, it
    does not end the service)."""
    if writer is None:
        return {}
    try:
        stats = writer.close()
    except LogError as e:
        return {"log_error": str(e), "log_dropped": sample_log(writer).dropped}
    return {"log_written": stats.samples_written, "log_dropped": stats.samples_dropped}


def run_realtime_side(args: RealtimeArgs) -> None:
    """The real-time process (started by :class:`~ecp_rt.service.rt_process.RealtimeProcess`):
    attach to both rings, take the real-time settings, :meth:`RealtimeSide.serve`. An error
    before ``ready`` (the board cannot be opened) is sent as the ``failed`` report, exit code 1."""
    if args.options.process_setup is not None:
        args.options.process_setup()
    signal_on_parent_death(signal.SIGTERM)
    commands = Ring.attach(args.command_ring, schema=COMMAND_SCHEMA)
    reports = Ring.attach(args.report_ring, schema=REPORT_SCHEMA)
    code = 0
    try:
        sender = ReportSender(reports, MonotonicClock().now)
        try:
            side = RealtimeSide(args.options, CommandReader(commands), sender)
        except EcpRtError as e:
            sender.report("failed", {"error": _picklable(e)}, REPORT_TIMEOUT_S)
            sys.exit(1)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, side.on_signal)
        if os.getppid() != args.parent_pid:  # the service died before the signal was set up
            return
        rt = side.realtime = apply_realtime(side.cfg, scheduling=args.options.realtime)
        for warning in rt.warnings:
            _log.warning("%s", warning)
        try:
            side.serve()
        except Exception as e:
            if not isinstance(e, EcpRtError):
                _log.exception("internal error in the real-time process (board closed)")
            sender.report("failed", {"error": _picklable(e)}, REPORT_TIMEOUT_S)
            code = 1
        finally:
            rt.restore()
    finally:
        commands.close()
        reports.close()
    sys.exit(code)


def _picklable(e: BaseException) -> BaseException:
    """``e`` if it survives pickling (the package's errors do), else an :class:`EcpRtError`
    with its text."""
    import pickle

    try:
        pickle.loads(pickle.dumps(e))
    except Exception:
        return EcpRtError(f"{type(e).__name__}: {e}")
    return e
