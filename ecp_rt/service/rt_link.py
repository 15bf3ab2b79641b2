"""The two shared-memory rings between the service process and the real-time process of
``ecp-rt serve``, and their records.

- **commands** (service -> real-time): ``COMMAND`` records, each one request the real-time side
  applies (``start``, ``stop``, ``estop``, ``change``, ``clear``, ``shutdown``). The real-time
  process reads them without waiting: while idle after each board read, while running from the
  loop's status tick (every 20 ms of loop time), so a change lands at a cycle boundary.
- **reports** (real-time -> service): the live telemetry (every n-th sample as a packed
  :data:`~ecp_rt.runtime.sample.SAMPLE_RECORD`, the loop's events, exactly as the log's ring
  carries them, :mod:`ecp_rt.runtime.ring_log`) and ``REPORT`` records (``ready``, ``failed``,
  ``state``, ``snapshot``).

``COMMAND`` and ``REPORT`` payloads are pickles of ``(name, dict)``: both ends are this package,
in processes of one service, over segments only their user can open (mode 0600). A record of a
kind, a name or a shape this code does not write is a :class:`~ecp_rt.runtime.ring.RingError`:
the reader stops rather than guess.

Both rings are made by the service process, which owns them (and unlinks them, also when it is
killed: its resource tracker does); the real-time process attaches. Each has one producer: the
real-time process's main thread for reports; the service's threads (socket, Foxglove, main) take
:class:`CommandSender`'s lock.
"""

from __future__ import annotations

import pickle
import threading
import time
import zlib
from collections.abc import Callable
from typing import Any, NamedTuple

from ecp_rt.runtime.ring import Ring, RingError
from ecp_rt.runtime.ring_log import (
    EVENT,
    REJECT,
    RING_LOG_SCHEMA,
    SAMPLE,
    Reject,
    RingEvent,
    RingLog,
    decode,
)
from ecp_rt.runtime.sample import Sample

__all__ = [
    "COMMANDS",
    "COMMAND_RING_BYTES",
    "COMMAND_SCHEMA",
    "REPORTS",
    "REPORT_RING_BYTES",
    "REPORT_SCHEMA",
    "CommandReader",
    "CommandSender",
    "Message",
    "ReportReader",
    "ReportSender",
]

COMMAND, REPORT = 1, 6  # REPORT beside ring_log's SAMPLE 1, EVENT 2, REJECT 4 on the report ring
COMMANDS = frozenset({"start", "stop", "estop", "change", "clear", "shutdown"})
REPORTS = frozenset({"ready", "failed", "state", "snapshot"})
_VERSION = 1  # raise with any change of the records or their names
COMMAND_SCHEMA = zlib.crc32(f"ecp-rt commands {_VERSION}".encode())
REPORT_SCHEMA = zlib.crc32(f"ecp-rt reports {_VERSION}".encode()) << 32 | (
    RING_LOG_SCHEMA & 0xFFFFFFFF
)
COMMAND_RING_BYTES = 256 << 10  # a start's configuration is a few kB; commands are rare
REPORT_RING_BYTES = 1 << 20  # ~5 s of telemetry at 1 kHz undecimated
_WAIT_S = 0.001


class Message(NamedTuple):
    """A command or a report: its name and its arguments."""

    name: str
    args: dict[str, Any]


def _pack(name: str, args: dict[str, Any]) -> bytes:
    return pickle.dumps((name, args), protocol=pickle.HIGHEST_PROTOCOL)


def _unpack(payload: bytes, names: frozenset[str], what: str) -> Message:
    try:
        name, args = pickle.loads(payload)
    except Exception as e:  # anything unpickling can raise: the record is not one we wrote
        raise RingError(f"malformed {what} record: {type(e).__name__}: {e}") from None
    if name not in names or not isinstance(args, dict):
        raise RingError(f"{what} {name!r} is not one this code knows ({', '.join(sorted(names))})")
    return Message(name, args)


def _send_waiting(ring: Ring, kind: int, payload: bytes, timeout_s: float) -> bool:
    """Append, waiting up to ``timeout_s`` for room; False (the drop counted) if none came."""
    if len(payload) >= ring.capacity:
        raise RingError(f"a record of {len(payload)} bytes cannot fit a ring of {ring.capacity}")
    deadline = time.monotonic() + timeout_s
    while not ring.fits(len(payload)):
        if time.monotonic() > deadline:
            ring.drop(kind)
            return False
        time.sleep(_WAIT_S)
    return ring.append(kind, payload)


class CommandSender:
    """The service's end of the command ring: :meth:`send` from any of its threads."""

    def __init__(self, ring: Ring) -> None:
        self._ring = ring
        self._lock = threading.Lock()

    def send(self, name: str, timeout_s: float = 1.0, **args: Any) -> bool:
        """Queue command ``name``; False if the ring had no room within ``timeout_s`` (the
        real-time process reads no commands: it hangs or has died)."""
        if name not in COMMANDS:
            raise ValueError(f"unknown command {name!r}")
        with self._lock:
            return _send_waiting(self._ring, COMMAND, _pack(name, args), timeout_s)

    @property
    def reader_age_s(self) -> float:
        """Seconds since the real-time process last read the ring (its sign of life)."""
        return self._ring.heartbeat_age_s()


class CommandReader:
    """The real-time process's end of the command ring: :meth:`poll` never waits."""

    def __init__(self, ring: Ring) -> None:
        self._ring = ring

    def poll(self) -> list[Message]:
        """The commands queued since the last poll, oldest first (a heartbeat for the service);
        a :class:`RingError` for a record this code does not write."""
        ring = self._ring
        ring.beat()
        records = ring.read()
        out = []
        for kind, payload in records:
            if kind != COMMAND:
                raise RingError(f"command ring record of kind {kind} is not one this code writes")
            out.append(_unpack(payload, COMMANDS, "command"))
        return out


class ReportSender:
    """The real-time process's end of the report ring, and its live telemetry sink
    (:class:`~ecp_rt.service.telemetry.LiveSink`): samples and events never wait (a full ring
    drops and counts them); :meth:`report` waits for room up to its timeout."""

    def __init__(self, ring: Ring, clock: Callable[[], float]) -> None:
        self._ring = ring
        self._log = RingLog(ring, clock=clock)

    def sample(self, sample: Sample) -> None:
        """A live sample (decimated by the caller)."""
        self._log.log_sample(sample)

    def event(self, kind: str, detail: dict[str, Any], t_host_s: float | None = None) -> None:
        """A run event."""
        self._log.log_event(kind, detail, t_host_s)

    def report(self, name: str, args: dict[str, Any], timeout_s: float = 0.0) -> bool:
        """Send report ``name``; with ``timeout_s`` 0 (in the loop) never waits. False if there
        was no room (counted as a drop of ``REPORT``)."""
        if name not in REPORTS:
            raise ValueError(f"unknown report {name!r}")
        payload = _pack(name, args)
        if timeout_s <= 0:
            return self._ring.append(REPORT, payload)
        return _send_waiting(self._ring, REPORT, payload, timeout_s)


class ReportReader:
    """The service's end of the report ring."""

    def __init__(self, ring: Ring) -> None:
        self._ring = ring
        self.rejected = 0  # samples the real-time side could not pack (its log has them)

    def read(self) -> list[Sample | RingEvent | Message]:
        """The reports since the last read, oldest first; a :class:`RingError` for a record
        this code does not write."""
        ring = self._ring
        ring.beat()
        out: list[Sample | RingEvent | Message] = []
        for kind, payload in ring.read():
            if kind == REPORT:
                out.append(_unpack(payload, REPORTS, "report"))
            elif kind in (SAMPLE, EVENT, REJECT):
                rec = decode(kind, payload)
                if isinstance(rec, Reject):
                    self.rejected += 1
                else:
                    assert isinstance(rec, (Sample, RingEvent))
                    out.append(rec)
            else:
                raise RingError(f"report ring record of kind {kind} is not one this code writes")
        return out

    def drops(self) -> dict[str, int]:
        """What the real-time side could not send for want of room, by record kind."""
        ring = self._ring
        return {
            "samples": ring.drops(SAMPLE),
            "events": ring.drops(EVENT),
            "reports": ring.drops(REPORT),
        }
