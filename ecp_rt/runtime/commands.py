"""Changes queued for the control loop from other threads, applied at a cycle boundary.

The service's I/O thread checks a request and puts the change here; the loop applies everything
queued just before its next controller step, so a change never lands half-way through a step and
the request path never waits on the loop. Each applied change is an event in the run log, with the
``seq`` of the sample whose step it came before and what the change returned (the reference it
set, as ``applied_reference``), so that replay can apply it at the same step.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from ecp_rt.control.trajectory import move, reference_from_spec

if TYPE_CHECKING:
    from ecp_rt.control.controllers import Controller

Apply = Callable[["Controller"], "dict[str, Any] | None"]
EventSink = Callable[[str, dict[str, Any]], None]


class LoopCommands:
    """A queue of ``(event kind, event detail, change)``; ``put`` from any thread, ``apply_all``
    from the loop's."""

    def __init__(self) -> None:
        self.pending: deque[tuple[str, dict[str, Any], Apply]] = deque()

    def put(self, kind: str, detail: dict[str, Any], change: Apply) -> None:
        """Queue ``change`` (called with the controller) and the event that records it."""
        self.pending.append((kind, detail, change))

    def apply_all(self, controller: Controller, event: EventSink, seq: int) -> int:
        """Apply every queued change in order before the step of sample ``seq``, logging each
        (its detail, ``seq`` and what the change returned); returns how many were applied."""
        n = 0
        while self.pending:
            kind, detail, change = self.pending.popleft()
            applied = change(controller)
            event(kind, {**detail, **(applied or {}), "seq": seq})
            n += 1
        return n


@dataclass(frozen=True)
class SetReference:
    """The change that makes the controller follow the reference of ``spec``
    (:meth:`~ecp_rt.control.trajectory.Trajectory.spec`); it returns the spec for the log
    (``applied_reference``), which replay applies at the same step. A value, not a closure: it
    crosses from the service's process to the loop's."""

    spec: dict[str, Any]

    def __call__(self, controller: Controller) -> dict[str, Any]:
        """Apply it to ``controller``; the event's ``applied_reference``."""
        trajectory = reference_from_spec(self.spec)
        controller.set_reference(trajectory)
        return {"applied_reference": trajectory.spec()}


@dataclass(frozen=True)
class MoveReference:
    """The change that moves the reference from where it is to ``offset_m`` (from the running
    experiment's configured set point) along a minimum-jerk path of ``rise_s``, then holds it."""

    offset_m: float
    rise_s: float

    def __call__(self, controller: Controller) -> dict[str, Any]:
        """Apply it to ``controller``; the event's ``applied_reference``."""
        path = move(self.offset_m, self.rise_s, controller.reference_offset())
        controller.set_reference(path)
        return {"applied_reference": path.spec()}


__all__ = ["LoopCommands", "MoveReference", "SetReference"]
