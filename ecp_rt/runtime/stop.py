"""Why a run stops: the stop kinds, the reason of one stop, and the flag a signal handler sets.

Kept free of heavy imports, so that ``ecp-rt run`` can install its SIGINT/SIGTERM handlers before it
loads numpy, scipy and the controller: a signal during start-up then ends the run cleanly (exit
130/143 with its summary) instead of killing the process.
"""

from __future__ import annotations

import enum
import signal
from dataclasses import dataclass

__all__ = ["SAFETY_STOPS", "StopFlag", "StopKind", "StopReason", "install_signal_handlers"]


class StopKind(enum.Enum):
    """Why a run ended."""

    DURATION = "duration"  # the requested duration was reached
    SIGNAL = "signal"  # SIGINT / SIGTERM
    REQUEST = "request"  # stop requested by the program (not a signal)
    FAULT = "fault"  # a board fault bit, or the board dropped the amplifier
    TRAVEL = "travel"  # a cart outside the configured travel
    JUMP = "jump"  # implausible encoder jump or non-finite position
    NAN = "nan"  # the controller produced a non-finite force
    OVERRUN = "overrun"  # too many consecutive deadline misses
    LINK = "link"  # no sample from the board within the link timeout, or the board failed
    LOG = "log"  # the log writer failed
    ERROR = "error"  # an exception in the loop (a bug)


SAFETY_STOPS = frozenset(
    {StopKind.FAULT, StopKind.TRAVEL, StopKind.JUMP, StopKind.NAN, StopKind.OVERRUN}
)


@dataclass(frozen=True)
class StopReason:
    """Why the loop stopped, in words; ``signum`` for a signal."""

    kind: StopKind
    message: str
    signum: int | None = None

    def __str__(self) -> str:
        return f"{self.kind.value}: {self.message}"


class StopFlag:
    """Polled by the loop once per tick. :meth:`on_signal` can be installed as a signal handler:
    it only stores the signal number (no other work in the handler)."""

    __slots__ = ("value",)

    def __init__(self) -> None:
        self.value: int | StopReason | None = None

    def on_signal(self, signum: int, frame: object = None) -> None:
        """Signal handler: remember the signal."""
        self.value = signum

    def request(self, reason: StopReason) -> None:
        """Ask the loop to stop at its next tick (from any thread)."""
        self.value = reason

    def reason(self) -> StopReason | None:
        """The stop requested so far, as a :class:`StopReason`."""
        v = self.value
        if v is None or isinstance(v, StopReason):
            return v
        name = signal.Signals(v).name
        return StopReason(StopKind.SIGNAL, f"{name} received", signum=v)


def install_signal_handlers(flag: StopFlag) -> dict[int, object]:
    """Make SIGINT and SIGTERM set ``flag`` (main thread only); returns the previous handlers by
    signal."""
    return {int(sig): signal.signal(sig, flag.on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
