"""The service process's handle on its real-time process: start it, talk to it, end it.

:class:`RealtimeProcess` makes the two rings (:mod:`ecp_rt.service.rt_link`), starts the
real-time process (``spawn``: the service has threads; :func:`~ecp_rt.service.rt_side.
run_realtime_side`) from the calling thread, which must be the service's main thread (the kernel
signals the child when that thread ends, ``PR_SET_PDEATHSIG``), and waits for its ``ready``
report: by then the board is open. :meth:`RealtimeProcess.stop` asks it to end, as a signal would,
and waits until it has (the experiment's log closed, the board closed), killing it only after
its grace.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import time
from collections.abc import Callable

from ecp_rt.errors import EcpRtError
from ecp_rt.runtime.ring import Ring, RingError
from ecp_rt.runtime.ring_log import RingEvent
from ecp_rt.runtime.sample import Sample
from ecp_rt.service.options import ServiceOptions
from ecp_rt.service.rt_link import (
    COMMAND_RING_BYTES,
    COMMAND_SCHEMA,
    REPORT_RING_BYTES,
    REPORT_SCHEMA,
    CommandSender,
    Message,
    ReportReader,
)
from ecp_rt.service.rt_side import RealtimeArgs, run_realtime_side

__all__ = ["RealtimeProcess", "RealtimeProcessError"]

Report = Sample | RingEvent | Message
_log = logging.getLogger(__name__)
_POLL_S = 0.01


class RealtimeProcessError(EcpRtError):
    """The real-time process did not start, or ended unasked."""


class RealtimeProcess:
    """The real-time process and both rings; :attr:`commands` sends, :meth:`reports` reads.

    Args:
        options: what the service was asked to do (the process opens the board of it).
        on_report: what is done with each report read while this handle waits (start, stop).
        start_timeout_s: how long the process may take to start and open the board.
    """

    def __init__(
        self,
        options: ServiceOptions,
        on_report: Callable[[Report], None],
        start_timeout_s: float = 120.0,
    ) -> None:
        self._on_report = on_report
        self._command_ring = Ring.create(COMMAND_RING_BYTES, schema=COMMAND_SCHEMA)
        self._report_ring = Ring.create(REPORT_RING_BYTES, schema=REPORT_SCHEMA)
        self.commands = CommandSender(self._command_ring)
        self._reports = ReportReader(self._report_ring)
        args = RealtimeArgs(options, self._command_ring.name, self._report_ring.name, os.getpid())
        ctx = multiprocessing.get_context("spawn")
        self._process = ctx.Process(target=run_realtime_side, args=(args,), name="ecp-rt-loop")
        try:
            self._process.start()
            self.ready = self._wait_ready(start_timeout_s)
        except BaseException:
            self._end(0.0)
            raise

    @property
    def pid(self) -> int | None:
        """The real-time process's id."""
        return self._process.pid

    @property
    def exitcode(self) -> int | None:
        """Its exit code once it has ended (negative: the signal that ended it)."""
        return self._process.exitcode

    def alive(self) -> bool:
        """True while the process runs."""
        return self._process.is_alive()

    def kill(self) -> None:
        """SIGKILL it (it takes no commands): the board's watchdog disables the amplifier."""
        self._process.kill()

    def silent_s(self) -> float:
        """Seconds since it last read its commands."""
        return self.commands.reader_age_s

    def reports(self) -> list[Report]:
        """What it reported since the last call (a :class:`RingError` for a record this code does
        not write)."""
        return self._reports.read()

    def drops(self) -> dict[str, int]:
        """Reports it could not send for want of room, by kind."""
        return self._reports.drops()

    def _wait_ready(self, timeout_s: float) -> Message:
        deadline = time.monotonic() + timeout_s
        while True:
            for item in self.reports():
                if isinstance(item, Message) and item.name == "ready":
                    return item
                if isinstance(item, Message) and item.name == "failed":
                    error = item.args.get("error")
                    raise (
                        error
                        if isinstance(error, BaseException)
                        else RealtimeProcessError(f"the real-time process failed: {error!r}")
                    )
                self._on_report(item)
            if not self._process.is_alive():
                raise RealtimeProcessError(
                    f"the real-time process exited (code {self._process.exitcode}) before it "
                    "opened the board"
                )
            if time.monotonic() > deadline:
                raise RealtimeProcessError(
                    f"the real-time process did not open the board within {timeout_s:g} s"
                )
            time.sleep(_POLL_S)

    def stop(self, signum: int, timeout_s: float = 30.0) -> None:
        """Ask it to end as on signal ``signum`` (the experiment stopped safely, its log closed,
        the board closed), pass on its reports until it has, and remove the rings. After
        ``timeout_s`` it is terminated, then killed (the board's watchdog disables the
        amplifier)."""
        if self._process.is_alive():
            self.commands.send("shutdown", signum=signum)
        self._end(timeout_s)

    def _end(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        try:
            while self._process.is_alive() and time.monotonic() < deadline:
                for item in self.reports():
                    self._on_report(item)
                time.sleep(_POLL_S)
        except RingError as e:  # ending anyway: what it would still report is in its log
            _log.error("the real-time process's reports cannot be read any more: %s", e)
        finally:
            if self._process.pid is not None:
                if self._process.is_alive():
                    self._process.terminate()
                    self._process.join(5.0)
                if self._process.is_alive():
                    self._process.kill()
                self._process.join()
            self._command_ring.close()
            self._report_ring.close()
