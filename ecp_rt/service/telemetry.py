"""Live telemetry of the service: what a viewer (Foxglove) is given, and the tee that gives it.

The loop logs every sample to MCAP; :class:`TelemetryTee` stands in for the loop's logger, passes
everything on to it and hands every ``decimation``-th sample and every event to the telemetry
sinks. A sink's methods run on the thread that calls them (the loop's, for samples while
running): they must only enqueue, never block or do real work.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

from ecp_rt.hal.board import BoardSample
from ecp_rt.runtime.sample import Sample, SampleLog

_NAN2 = (math.nan, math.nan)
_NAN5 = (math.nan,) * 5


class LiveSink(Protocol):
    """Where the loop's live samples (decimated) and events go."""

    def sample(self, sample: Sample) -> None:
        """A sample (decimated); called on the loop's thread while running: only enqueue."""

    def event(self, kind: str, detail: dict[str, Any], t_host_s: float | None = None) -> None:
        """A run event (enable, overrun, fault, setpoint, ...) at host time ``t_host_s`` (None:
        now)."""


class Telemetry(LiveSink, Protocol):
    """A live viewer: samples and events, and the service's state."""

    def state(self, status: dict[str, Any]) -> None:
        """The service's status after a change of state."""


def decimation_for(rate_hz: float, telemetry_hz: float) -> int:
    """Every how many samples one goes to the viewer: ``rate_hz / telemetry_hz``, at least 1."""
    if not (math.isfinite(telemetry_hz) and telemetry_hz > 0):
        raise ValueError(f"the telemetry rate must be > 0 Hz, got {telemetry_hz!r}")
    return max(1, round(rate_hz / telemetry_hz))


class TelemetryTee:
    """The loop's logger for a service experiment: everything to ``log``, every ``decimation``-th
    sample and all events to ``sinks``."""

    def __init__(self, log: SampleLog, sinks: Sequence[LiveSink], decimation: int) -> None:
        self._log, self._sinks, self._every = log, tuple(sinks), max(1, int(decimation))
        self._n = 0

    def log_sample(self, sample: Sample) -> None:
        """Log ``sample``; pass it on when it is the decimation's turn."""
        self._log.log_sample(sample)
        self._n += 1
        if self._n >= self._every:
            self._n = 0
            for sink in self._sinks:
                sink.sample(sample)

    def log_event(
        self, kind: str, detail: Mapping[str, Any] | None = None, t_host_s: float | None = None
    ) -> None:
        """Log the event and pass it on."""
        self._log.log_event(kind, detail, t_host_s=t_host_s)
        d = dict(detail or {})
        for sink in self._sinks:
            sink.event(kind, d, t_host_s)

    @property
    def written(self) -> int:
        """The log's samples written."""
        return self._log.written

    @property
    def error(self) -> BaseException | None:
        """The log's writer error, if any."""
        return self._log.error


def idle_sample(s: BoardSample, t_host_s: float, q: tuple[float, float]) -> Sample:
    """A board sample read while idle (positions ``q``, m), as a :class:`Sample` (no controller:
    its fields NaN)."""
    nan = math.nan
    return Sample(
        t_host_s, s.t_board_s, s.seq, s.counts, q, _NAN2, _NAN5, nan, nan, nan, 0.0, 0.0, 0.0,
        s.status,
    )  # fmt: skip


__all__ = ["LiveSink", "Telemetry", "TelemetryTee", "decimation_for", "idle_sample"]
