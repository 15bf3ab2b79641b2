"""Exit codes of the ``ecp-rt`` commands: the one place where a situation becomes a number.

The library's errors say what went wrong (:mod:`ecp_rt.errors` and each package's own errors) and
carry no exit code; the CLI maps them here. Errors are named by their qualified names, so that this
module imports nothing: ``ecp-rt ctl`` stays quick, and an error whose module was never imported
simply never occurs. ``tests/test_cli.py`` checks that every name resolves and that every error
class of the package has a code.
"""

from __future__ import annotations

import signal
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ecp_rt.runtime.run import RunSummary

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_USAGE = 2  # bad configuration or arguments, a refused request
EXIT_DESIGN = 3  # infeasible or failed H-infinity design (and a `ctl wait` that timed out)
EXIT_OUTPUT = 4  # a log or an output cannot be written or read
EXIT_BOARD = 5  # the board (or the service, or a Dask scheduler) cannot be reached or failed
EXIT_SAFETY_STOP = 6
EXIT_FIT_UNUSABLE = 7

EXIT_CTL_REFUSED = EXIT_USAGE
EXIT_CTL_TIMED_OUT = 3
EXIT_CTL_UNREACHABLE = EXIT_BOARD

#: the codes of ``ecp-rt run`` (its --help lists them)
RUN_EXIT_CODES: dict[int, str] = {
    EXIT_OK: "the run ended as requested (--duration reached)",
    EXIT_INTERNAL: "internal error",
    EXIT_USAGE: "bad configuration or arguments",
    EXIT_DESIGN: "infeasible or failed H-infinity design",
    EXIT_OUTPUT: "the log cannot be written (an existing file without --overwrite, a missing "
    "directory, or writing failed during the run)",
    EXIT_BOARD: "the board cannot be opened, refused or sent an implausible HELLO reply, or the "
    "link to it failed",
    EXIT_SAFETY_STOP: "safety stop: board fault, a board state the daemon cannot interpret (fail "
    "closed), travel limit, implausible encoder jump, non-finite force, overruns",
    130: "stopped by SIGINT (Ctrl-C), cleanly",
    143: "stopped by SIGTERM, cleanly",
}

#: error class (module.qualname) -> exit code; a class not listed takes its nearest listed base's
ERROR_EXIT_CODES: dict[str, int] = {
    "ecp_rt.errors.EcpRtError": EXIT_INTERNAL,
    "ecp_rt.errors.ConfigError": EXIT_USAGE,
    "ecp_rt.errors.UsageError": EXIT_USAGE,
    "ecp_rt.errors.DesignError": EXIT_DESIGN,
    "ecp_rt.errors.LogError": EXIT_OUTPUT,
    "ecp_rt.errors.OutputError": EXIT_OUTPUT,
    "ecp_rt.runtime.ring.RingError": EXIT_OUTPUT,  # the log's shared-memory ring
    "ecp_rt.hal.board.BoardError": EXIT_BOARD,
    "ecp_rt.protocol.errors.ProtocolError": EXIT_BOARD,  # a frame that violates the protocol
    "ecp_rt.ident.logs.IdentificationError": EXIT_USAGE,
    "ecp_rt.sweep.spec.SweepError": EXIT_USAGE,
    "ecp_rt.sweep.engine.SchedulerError": EXIT_BOARD,
    "ecp_rt.service.socket_server.SocketInUse": EXIT_USAGE,
    # the service's real-time process did not come up with the board open
    "ecp_rt.service.rt_process.RealtimeProcessError": EXIT_BOARD,
    "ecp_rt.cli.service.ServiceUnreachable": EXIT_CTL_UNREACHABLE,
    "ecp_rt.service.wire.BadReply": EXIT_CTL_UNREACHABLE,  # an answer that is not a reply
}


def qualified_name(cls: type) -> str:
    """``module.qualname`` of a class, the key of :data:`ERROR_EXIT_CODES`."""
    return f"{cls.__module__}.{cls.__qualname__}"


def exit_code_of(error: BaseException) -> int:
    """The exit code for an error that ends a command: that of its class or nearest listed base."""
    for cls in type(error).__mro__:
        code = ERROR_EXIT_CODES.get(qualified_name(cls))
        if code is not None:
            return code
    return EXIT_INTERNAL


def run_exit_code(summary: RunSummary) -> int:
    """The exit code of ``ecp-rt run`` for a run's summary (see :data:`RUN_EXIT_CODES`)."""
    from ecp_rt.runtime.stop import SAFETY_STOPS, StopKind

    if summary.error is not None:
        return exit_code_of(summary.error)
    kind = summary.stop.kind
    if kind is StopKind.SIGNAL:
        return 128 + (summary.stop.signum or int(signal.SIGINT))
    if kind in (StopKind.DURATION, StopKind.REQUEST):
        return EXIT_OUTPUT if summary.data["log_error"] is not None else EXIT_OK
    if kind in SAFETY_STOPS:
        return EXIT_SAFETY_STOP
    if kind is StopKind.LINK:
        return EXIT_BOARD
    if kind is StopKind.LOG:
        return EXIT_OUTPUT
    return EXIT_INTERNAL


__all__ = [
    "ERROR_EXIT_CODES",
    "EXIT_BOARD",
    "EXIT_CTL_REFUSED",
    "EXIT_CTL_TIMED_OUT",
    "EXIT_CTL_UNREACHABLE",
    "EXIT_DESIGN",
    "EXIT_FIT_UNUSABLE",
    "EXIT_INTERNAL",
    "EXIT_OK",
    "EXIT_OUTPUT",
    "EXIT_SAFETY_STOP",
    "EXIT_USAGE",
    "RUN_EXIT_CODES",
    "exit_code_of",
    "qualified_name",
    "run_exit_code",
]
