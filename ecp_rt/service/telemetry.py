"""Live telemetry of the service: what a viewer (Foxglove) is given, and the tee that gives it.

The loop logs every sample to MCAP; :class:`TelemetryTee` stands in for the loop's logger, passes
everything on to it and hands every ``decimation``-th sample and every event to the telemetry
sinks. A sink's methods run on the thread that calls them (the loop's, for samples while
running): they must only enqueue, never block or do real work.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

from ecp_rt.hal.board import BoardSample
from ecp_rt.runtime.sample import Sample, SampleLog

# the live sample's fields, for Foxglove's /sample and the dashboard's stream:
# (name, JSON type, description, value of a Sample)
SAMPLE_FIELDS: tuple[tuple[str, str, str, Callable[[Sample], Any]], ...] = (
    ("t_host_s", "number", "host monotonic time [s]", lambda s: s.t_host_s),
    ("t_board_s", "number", "board sample clock [s]", lambda s: s.t_board_s),
    ("seq", "integer", "board sequence number", lambda s: s.seq),
    ("counts1", "integer", "encoder counts of cart 1", lambda s: s.counts[0]),
    ("counts2", "integer", "encoder counts of cart 2", lambda s: s.counts[1]),
    ("q1_m", "number", "position of cart 1 [m]", lambda s: s.q_m[0]),
    ("q2_m", "number", "position of cart 2 [m]", lambda s: s.q_m[1]),
    ("r1_m", "number", "set point of cart 1 [m] (null: none)", lambda s: s.r_m[0]),
    ("r2_m", "number", "set point of cart 2 [m] (null: none)", lambda s: s.r_m[1]),
    ("e1_m", "number", "error q1 - r1 [m]", lambda s: s.e_m[0]),
    ("e2_m", "number", "error q2 - r2 [m]", lambda s: s.e_m[1]),
    *(
        (f"xi{i + 1}", "number", f"filter state x{i + 1}", lambda s, i=i: s.xi[i])
        for i in range(5)
    ),
    ("tau_d_n", "number", "regulator force tau_d [N]", lambda s: s.tau_d_n),
    ("u_n", "number", "attenuator force u [N]", lambda s: s.u_n),
    ("tau_cmd_n", "number", "commanded force tau_d + u [N]", lambda s: s.tau_cmd_n),
    ("tau_n", "number", "saturated force sent to the board [N]", lambda s: s.tau_n),
    ("lateness_us", "number", "lateness of the tick against its deadline [us]",
     lambda s: s.lateness_us),
    ("compute_us", "number", "compute time of the tick [us]", lambda s: s.compute_us),
    ("status", "integer", "board status bits (named on /status of the MCAP log)",
     lambda s: s.status),
)  # fmt: skip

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


class Controlled(Protocol):
    """What a live viewer that also takes commands (the Foxglove bridge, the dashboard) needs of
    the service (:class:`~ecp_rt.service.service.Service`)."""

    def handle(self, cmd: str, args: dict[str, Any], source: str = ...) -> Any:
        """Check a request and send it on; raise RequestRefused for a refused one."""

    def status(self) -> dict[str, Any]:
        """The service's status."""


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


def sample_message(s: Sample) -> dict[str, Any]:
    """A live sample as JSON-ready numbers by :data:`SAMPLE_FIELDS` name (NaN as None)."""
    out: dict[str, Any] = {}
    for name, kind, _, get in SAMPLE_FIELDS:
        v = get(s)
        out[name] = int(v) if kind == "integer" else (float(v) if math.isfinite(v) else None)
    return out


def idle_sample(s: BoardSample, t_host_s: float, q: tuple[float, float]) -> Sample:
    """A board sample read while idle (positions ``q``, m), as a :class:`Sample` (no controller:
    its fields NaN)."""
    nan = math.nan
    return Sample(
        t_host_s, s.t_board_s, s.seq, s.counts, q, _NAN2, _NAN5, nan, nan, nan, 0.0, 0.0, 0.0,
        s.status,
    )  # fmt: skip


__all__ = [
    "SAMPLE_FIELDS",
    "Controlled",
    "LiveSink",
    "Telemetry",
    "TelemetryTee",
    "decimation_for",
    "idle_sample",
    "sample_message",
]
