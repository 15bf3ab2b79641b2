"""The kinds of the run's events: one enumeration for the loop that emits them, the service that
queues changes, the log that writes and reads them and the live view that shows them. The values
are the strings the run log has always held (a :class:`~enum.StrEnum` compares equal to them)."""

from __future__ import annotations

from enum import StrEnum


class EventKind(StrEnum):
    """What an event of the run's ``/event`` channel records."""

    ENABLE = "enable"  # the amplifier enabled, the loop begins
    DISABLE = "disable"  # zero force and the amplifier disabled at the end
    FAULT = "fault"  # a board fault or a safety stop's detail
    OVERRUN = "overrun"  # a deadline missed
    SEQ_GAP = "seq_gap"  # samples the link lost
    LINK_STATS = "link_stats"  # the link's counters at the end
    SHUTDOWN = "shutdown"  # the run's last record: how it ended
    DROP = "drop"  # samples the log writer could not keep up with
    SETPOINT = "setpoint"  # the set point moved online
    REFERENCE = "reference"  # the reference changed online
    REFUSED = "refused"  # a request refused while running
