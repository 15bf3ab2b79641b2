"""Changes queued for the control loop from other threads, applied at a cycle boundary.

The service's I/O thread checks a request and puts the change here; the loop applies everything
queued just before its next controller step, so a change never lands half-way through a step and
the request path never waits on the loop. Each applied change is an event in the run log.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ecp_rt.control import Controller

Apply = Callable[["Controller"], None]
EventSink = Callable[[str, dict[str, Any]], None]


class LoopCommands:
    """A queue of ``(event kind, event detail, change)``; ``put`` from any thread, ``apply_all``
    from the loop's."""

    def __init__(self) -> None:
        self.pending: deque[tuple[str, dict[str, Any], Apply]] = deque()

    def put(self, kind: str, detail: dict[str, Any], change: Apply) -> None:
        """Queue ``change`` (called with the controller) and the event that records it."""
        self.pending.append((kind, detail, change))

    def apply_all(self, controller: Controller, event: EventSink) -> int:
        """Apply every queued change in order, logging each; returns how many were applied."""
        n = 0
        while self.pending:
            kind, detail, change = self.pending.popleft()
            change(controller)
            event(kind, detail)
            n += 1
        return n


__all__ = ["LoopCommands"]
