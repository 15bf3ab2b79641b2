"""The building blocks of an identification experiment: moves of cart 1, each a force law over time
that ends by itself (a time, or a condition on the measured positions).

An experiment is a list of moves run one after another (:class:`~ecp_rt.ident.experiments.
Experiment`). A move sees a :class:`MoveContext` (its own time, the positions now and at its start,
cart 1's velocity estimate) and returns the force for the coming period, or ``None`` when it is
done. Moves never need to be exact: the fit uses the force the loop logged, not the one a move
meant, so feedback in a move (to hold a speed or a position) is free to be simple.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol


@dataclass
class MoveContext:
    """What a move sees each sample (SI)."""

    t: float  # s since the move began
    y1: float  # m, cart 1 now
    y2: float  # m, cart 2 now
    v1: float  # m/s, cart 1's velocity estimate (filtered difference)
    y1_0: float  # m, cart 1 when the move began
    y2_0: float  # m, cart 2 when the move began


class Move(Protocol):
    """One part of an experiment."""

    def force(self, ctx: MoveContext) -> float | None:
        """The force on cart 1 for the coming period (N), or None when the move is done."""

    def reach_m(self) -> tuple[float, float]:
        """How far cart 1 may go below and above where the move begins (m, both >= 0): the
        experiment's travel check adds these up before it moves anything."""

    def max_duration_s(self) -> float:
        """The longest the move can last (s)."""

    def peak_force_n(self) -> float:
        """The largest force the move asks for (N)."""

    def displacement_m(self) -> float:
        """Where cart 1 ends relative to where it began, as planned (m; 0 if it comes back or
        stops on a condition)."""


class _AtRest:
    """Defaults of a move that leaves cart 1 where it was and asks for no force."""

    def peak_force_n(self) -> float:
        """No force."""
        return 0.0

    def displacement_m(self) -> float:
        """Cart 1 ends where it began."""
        return 0.0


@dataclass(frozen=True)
class Dwell(_AtRest):
    """Zero force for ``seconds``: the carts come to rest (every fitted segment starts at rest)."""

    seconds: float

    def max_duration_s(self) -> float:
        """Its time."""
        return self.seconds

    def force(self, ctx: MoveContext) -> float | None:
        """0 N until the time is up."""
        return 0.0 if ctx.t < self.seconds else None

    def reach_m(self) -> tuple[float, float]:
        """A coasting cart: the plan allows for it with its margin, not here."""
        return (0.0, 0.0)


@dataclass(frozen=True)
class BreakAway(_AtRest):
    """A force ramp on cart 1 (``rate_n_s``, direction ``sign``) until cart 1 has moved
    ``moved_m`` from its start (break-away), or the ramp reaches ``max_force_n`` (no motion)."""

    sign: float
    rate_n_s: float
    max_force_n: float
    moved_m: float = 5e-4

    def max_duration_s(self) -> float:
        """The whole ramp, when nothing moves."""
        return self.max_force_n / self.rate_n_s

    def peak_force_n(self) -> float:
        """The top of the ramp."""
        return self.max_force_n

    def force(self, ctx: MoveContext) -> float | None:
        """The ramp, until cart 1 moves or the ramp tops out."""
        f = self.rate_n_s * ctx.t
        if abs(ctx.y1 - ctx.y1_0) >= self.moved_m or f > self.max_force_n:
            return None
        return self.sign * f

    def reach_m(self) -> tuple[float, float]:
        """The motion before the force is cut, and a coast: a few times ``moved_m``."""
        r = 10.0 * self.moved_m
        return (r, 0.0) if self.sign < 0 else (0.0, r)


@dataclass(frozen=True)
class Track:
    """Cart 1 follows a path relative to its start under a PD law with velocity feed-forward:
    constant speed ``speed_m_s`` over ``distance_m`` (sign gives the direction), entered and left
    with ``accel_m_s2``. Ends at the path's end plus ``settle_s``, or as soon as cart 2 has moved
    ``stop_on_cart2_m`` from its start (when given: a gap traverse stops at the contact edge)."""

    distance_m: float
    speed_m_s: float
    accel_m_s2: float = 0.5
    kp_n_m: float = 400.0
    kd_n_s_m: float = 20.0
    feedforward_n_s_m: float = 2.0
    max_force_n: float = 4.0
    settle_s: float = 0.3
    stop_on_cart2_m: float | None = None

    def _path(self, t: float) -> tuple[float, float]:
        """Offset (m) and velocity (m/s) of the trapezoidal path at ``t``."""
        d, v, a = abs(self.distance_m), self.speed_m_s, self.accel_m_s2
        s = math.copysign(1.0, self.distance_m)
        ta = v / a
        if 2 * (0.5 * a * ta * ta) > d:  # too short to reach the speed: a triangle
            ta = math.sqrt(d / a)
            v = a * ta
        tc = (d - a * ta * ta) / v
        if t < ta:
            return s * 0.5 * a * t * t, s * a * t
        if t < ta + tc:
            return s * (0.5 * a * ta * ta + v * (t - ta)), s * v
        if t < 2 * ta + tc:
            u = 2 * ta + tc - t
            return s * (d - 0.5 * a * u * u), s * a * u
        return s * d, 0.0

    def max_duration_s(self) -> float:
        """The path and the settling time."""
        return self.duration_s() + self.settle_s

    def peak_force_n(self) -> float:
        """The PD law's ceiling."""
        return self.max_force_n

    def displacement_m(self) -> float:
        """The path's distance; 0 for a traverse that stops where cart 2 moves (unknown)."""
        return self.distance_m if self.stop_on_cart2_m is None else 0.0

    def duration_s(self) -> float:
        """Time of the path, without the settling time."""
        d, v, a = abs(self.distance_m), self.speed_m_s, self.accel_m_s2
        ta = v / a
        if a * ta * ta > d:
            return 2.0 * math.sqrt(d / a)
        return 2 * ta + (d - a * ta * ta) / v

    def force(self, ctx: MoveContext) -> float | None:
        """PD on the path, until it ends (or cart 2 moves)."""
        if self.stop_on_cart2_m is not None and abs(ctx.y2 - ctx.y2_0) >= self.stop_on_cart2_m:
            return None
        if ctx.t >= self.duration_s() + self.settle_s:
            return None
        r, vr = self._path(ctx.t)
        f = (
            self.kp_n_m * (ctx.y1_0 + r - ctx.y1)
            + self.kd_n_s_m * (vr - ctx.v1)
            + self.feedforward_n_s_m * vr
        )
        lim = self.max_force_n
        return lim if f > lim else -lim if f < -lim else f

    def reach_m(self) -> tuple[float, float]:
        """The path's distance (and a millimetre of tracking error)."""
        d = abs(self.distance_m) + 1e-3
        return (d, 0.0) if self.distance_m < 0 else (0.0, d)


@dataclass(frozen=True)
class Chirp(_AtRest):
    """A linear chirp force on cart 1, ``amplitude_n`` from ``f0_hz`` to ``f1_hz`` in
    ``seconds``, on top of a soft PD hold of cart 1 at its start (so friction cannot walk it
    away)."""

    amplitude_n: float
    f0_hz: float
    f1_hz: float
    seconds: float
    kp_n_m: float = 60.0
    kd_n_s_m: float = 4.0

    def max_duration_s(self) -> float:
        """Its time."""
        return self.seconds

    def peak_force_n(self) -> float:
        """The amplitude and the hold's force at a centimetre from the start."""
        return self.amplitude_n + 0.01 * self.kp_n_m

    def force(self, ctx: MoveContext) -> float | None:
        """The chirp plus the hold, for its time."""
        t = ctx.t
        if t >= self.seconds:
            return None
        k = (self.f1_hz - self.f0_hz) / self.seconds
        phase = 2.0 * math.pi * (self.f0_hz * t + 0.5 * k * t * t)
        hold = self.kp_n_m * (ctx.y1_0 - ctx.y1) - self.kd_n_s_m * ctx.v1
        return self.amplitude_n * math.sin(phase) + hold

    def reach_m(self) -> tuple[float, float]:
        """The excursion of a free mass of 0.5 kg or more at the lowest frequency, and a
        millimetre of drift."""
        w = 2.0 * math.pi * self.f0_hz
        r = self.amplitude_n / (0.5 * w * w) + 1e-3
        return (r, r)
