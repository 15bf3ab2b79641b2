"""Where cart 1 really touches cart 2: the two contact edges of the backlash, learned in closed loop
from the moments cart 2 starts to move.

The edges are values of the measured deflection ``y1 - y2`` (m): cart 1 pushes cart 2 forward at
the upper edge and back at the lower one. The configuration gives a belief
(``qdi - qdo +- c/2``, i.e. ``-(a+b)`` and ``-(a+b) - c``); a rig's gap and offsets differ from it.
Cart 2 has no force of its own, so when it leaves rest with cart 1 moving the same way, cart 1 is
on the edge on that side, pressing the spring by about the break-away compression ``Fc2 / k``: the
deflection then, less that compression, is a measurement of that edge. A start is accepted only
when cart 2 has rested for a while, then goes on moving the same way with cart 1, and the edge it
gives lies within the configured tolerance of the belief; anything else (a cart 2 that coasts, an
encoder's noise, a start that stops at once) teaches nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class EdgeLearning:
    """How starts of cart 2 are told from noise (m, samples)."""

    rest_samples: int = 50  # cart 2 must have rested this long before a start counts
    rest_band_m: float = 3e-5  # m, how far a resting cart 2 may seem to move (noise, counts)
    confirm_m: float = 1e-4  # m, how far cart 2 must then go, with cart 1, for the start to count
    confirm_samples: int = 50  # ... within this many samples
    tolerance_m: float = 0.01  # m, how far a learned edge may lie from the believed one


class ContactEdges:
    """The contact edges, believed at first, then learned (module docstring)."""

    def __init__(
        self, lower_m: float, upper_m: float, breakaway_m: float, learning: EdgeLearning
    ) -> None:
        if not lower_m < upper_m:
            raise ValueError(f"the lower edge {lower_m} m must lie below the upper {upper_m} m")
        self._believed = (lower_m, upper_m)
        self._breakaway = breakaway_m
        self._tolerance = learning.tolerance_m
        # the hot path's thresholds as plain attributes (observe runs every control period)
        self._band, self._rest_samples = learning.rest_band_m, learning.rest_samples
        self._confirm_m, self._confirm_samples = learning.confirm_m, learning.confirm_samples
        self.reset()

    def reset(self) -> None:
        """Back to the believed edges, nothing seen."""
        self.lower, self.upper = self._believed
        self._anchor = math.nan  # cart 2's resting position (NaN: none yet)
        self._rested = 0  # samples cart 2 has been within rest_band_m of the anchor
        self._start: tuple[float, float, float] | None = None  # (direction, y1, deflection)
        self._since_start = 0

    @property
    def centre(self) -> float:
        """The middle of the gap (m of deflection)."""
        return 0.5 * (self.lower + self.upper)

    @property
    def half_gap(self) -> float:
        """Half the gap between the edges (m)."""
        return 0.5 * (self.upper - self.lower)

    def observe(self, y1: float, y2: float) -> bool:
        """Take one sample of the positions (m); True when an edge has just been learned."""
        moved = y2 - self._anchor
        if self._start is not None:
            direction, y1_start, deflection = self._start
            self._since_start += 1
            if moved * direction >= self._confirm_m and (y1 - y1_start) * direction > 0.0:
                self._restart(y2)
                return self._learn(direction, deflection)
            if moved * direction < 0.0 or self._since_start >= self._confirm_samples:
                self._restart(y2)
            return False
        if -self._band <= moved <= self._band:
            self._rested += 1
        elif self._rested >= self._rest_samples:
            self._start = (1.0 if moved > 0.0 else -1.0, y1, y1 - y2)
            self._since_start = 0
        else:
            self._restart(y2)
        return False

    def _restart(self, y2: float) -> None:
        self._anchor, self._rested, self._start = y2, 0, None

    def _learn(self, direction: float, deflection: float) -> bool:
        edge = deflection - direction * self._breakaway
        lower_b, upper_b = self._believed
        believed = upper_b if direction > 0.0 else lower_b
        if abs(edge - believed) > self._tolerance:
            return False
        if direction > 0.0:
            if edge <= self.lower:
                return False
            self.upper = edge
        else:
            if edge >= self.upper:
                return False
            self.lower = edge
        return True
