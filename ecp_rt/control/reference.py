"""Reference paths for the carts' set points, in SI, as offsets from the configured set point.

:class:`SoftStart` is the approach the H-infinity controller can take from where cart 2 is at its
first sample to its set point (``controller.setpoint_ramp_s``): a minimum-jerk (quintic) path, so
position, velocity and acceleration are continuous and start and end at rest. The controller
regulates the error to the moving reference and feeds its acceleration and viscous force forward.
:class:`Later` adds a second path (a reference trajectory of :mod:`ecp_rt.control.trajectory`)
begun at a later time.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol


class PathPoint(NamedTuple):
    """The reference's offset from the set point (m), its velocity (m/s), its acceleration
    (m/s^2)."""

    offset: float
    velocity: float
    acceleration: float


AT_REST = PathPoint(0.0, 0.0, 0.0)


class Path(Protocol):
    """A path of offsets in time."""

    def at(self, t: float) -> PathPoint:
        """The offset, velocity and acceleration ``t`` s after the path's time 0."""


def minimum_jerk(tau: float) -> tuple[float, float, float]:
    """The normalized quintic ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5`` on ``[0, 1]`` and its first
    two derivatives with respect to ``tau`` (held at the ends outside the interval)."""
    if tau <= 0.0:
        return 0.0, 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0, 0.0
    t2 = tau * tau
    return (
        t2 * tau * (10.0 - 15.0 * tau + 6.0 * t2),
        30.0 * t2 * (1.0 - 2.0 * tau + t2),
        60.0 * tau * (1.0 - 3.0 * tau + 2.0 * t2),
    )


class SoftStart:
    """A minimum-jerk approach from ``start_offset`` (m from the set point) to it in ``duration_s``.

    ``duration_s = 0`` is the paper's step: the reference is on the set point from the start.
    """

    def __init__(self, start_offset: float, duration_s: float) -> None:
        if not duration_s >= 0.0:
            raise ValueError(f"soft-start duration {duration_s!r} s is not >= 0")
        self.start_offset = float(start_offset)
        self.duration_s = float(duration_s)

    def at(self, t: float) -> PathPoint:
        """The reference ``t`` seconds after the first sample."""
        if self.duration_s == 0.0 or t >= self.duration_s:
            return AT_REST
        T = self.duration_s
        s, ds, dds = minimum_jerk(t / T)
        o = self.start_offset
        return PathPoint(o * (1.0 - s), -o * ds / T, -o * dds / (T * T))


class Later:
    """``first`` plus ``then`` begun ``start_s`` later (``then`` at rest before it)."""

    def __init__(self, first: Path, then: Path, start_s: float) -> None:
        self.first, self.then, self.start_s = first, then, float(start_s)

    def at(self, t: float) -> PathPoint:
        """The sum of both paths at ``t``."""
        a, b = self.first.at(t), self.then.at(t - self.start_s)
        return PathPoint(
            a.offset + b.offset, a.velocity + b.velocity, a.acceleration + b.acceleration
        )
