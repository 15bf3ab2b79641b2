"""Clocks: the time base shared by the control loop, the run log and a simulated board (seconds).

:class:`MonotonicClock` is the host's monotonic clock (a real-time run); :class:`VirtualClock` is a
simulated one that only moves when something waits on it (a ``--fast`` run, faster than real time).
The loop code is the same for both: only the clock object differs.
"""

from __future__ import annotations

import time
from typing import Protocol

__all__ = ["Clock", "MonotonicClock", "VirtualClock"]


class Clock(Protocol):
    """Time base shared by the loop, the logger and a simulated board (seconds)."""

    def now(self) -> float:
        """Current time (s)."""

    def sleep_until(self, t: float) -> None:
        """Return at time ``t`` (at once if it has passed)."""


class MonotonicClock:
    """The host's monotonic clock; :meth:`sleep_until` sleeps to an absolute deadline."""

    now = staticmethod(time.monotonic)

    @staticmethod
    def sleep_until(t: float) -> None:
        """Sleep until the monotonic clock reads ``t``."""
        d = t - time.monotonic()
        if d > 0.0:
            time.sleep(d)


class VirtualClock:
    """A simulated clock: waiting on it jumps to the deadline at once (faster-than-real-time
    runs)."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = float(start_s)

    def now(self) -> float:
        """Current virtual time (s)."""
        return self._t

    def sleep_until(self, t: float) -> None:
        """Advance to ``t`` if it lies ahead."""
        if t > self._t:
            self._t = t

    def advance(self, dt_s: float) -> None:
        """Let ``dt_s`` of virtual time pass (simulated work, e.g. a slow controller in a test)."""
        self._t += dt_s
