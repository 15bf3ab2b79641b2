"""Reference trajectories for cart 2: steps, ramps, sinusoids, chirps and piecewise-linear lists.

A trajectory is a path of cart 2's set point as an offset from ``setpoint.qdo`` (m), in time from
its own start (s): :meth:`Trajectory.at` gives the offset, velocity and acceleration
(:class:`~ecp_rt.control.reference.PathPoint`); after its end it holds its last offset. Cart 1's
set point follows as the regulator requires (the controller adds eq 32's offset and, with the
contact set point, the side of the gap). The kinds, as ECP's Executive defines its trajectories:

- ``step``: to ``size_m``, dwell ``dwell_s``, back to 0, dwell; ``reps`` times. ``rise_s`` > 0
  shapes each step as a minimum-jerk move of that duration (0: a true step, as ECP's).
- ``ramp``: to ``size_m`` at ``speed_m_s``, dwell, back at the same speed, dwell; ``reps`` times.
- ``sine``: ``amplitude_m * sin(2 pi freq_hz t)`` for ``cycles`` whole periods.
- ``chirp``: ``amplitude_m * sin(phase)``, the frequency swept linearly from ``f0_hz`` to
  ``f1_hz`` over ``duration_s``.
- ``move``: from ``start_m`` to ``size_m`` along a minimum-jerk path over ``rise_s``, then held
  (how the service moves a set point while running).
- ``pwl``: straight lines between the points of a CSV file of ``time_s, offset_m`` rows (times
  from 0, increasing).

:func:`parse_reference` reads the command line's form, ``KIND:key=value,...`` (SI units, named
in the keys), or ``pwl:file=PATH``; :func:`check_reference` checks a trajectory against the
travel limits and the force limit before it starts. :meth:`Trajectory.spec` is the JSON-able form
the log records (a pwl's points included), which :func:`reference_from_spec` reads back.
"""

from __future__ import annotations

import bisect
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from ecp_rt.config import RigConfig
from ecp_rt.control.pwl_file import pwl_file_of, read_pwl_points
from ecp_rt.control.reference import AT_REST, PathPoint, minimum_jerk
from ecp_rt.errors import UsageError

# A reference keeps cart 2's and cart 1's set points this far inside the travel limits: room for
# the carts' overshoot while they follow it.
TRAVEL_MARGIN_M = 0.005
# The share of the force limit a path's feed-forward (inertia, viscous and Coulomb friction along
# it) may need: the rest is left to the feedback.
FORCE_SHARE = 0.8
MAX_PWL_POINTS = 1_000_000


@dataclass(frozen=True)
class Trajectory:
    """A reference path of cart 2 (offsets from the set point, m) with its parameters."""

    kind: str
    params: Mapping[str, Any]
    duration_s: float
    end_offset: float  # m, held after the end
    _at: Callable[[float], PathPoint]
    base_m: float = 0.0  # m, added to every offset from the start on (a set point moved online)

    def at(self, t: float) -> PathPoint:
        """The offset, velocity and acceleration ``t`` s after the start (at rest at 0 before it,
        holding ``end_offset`` after it), plus ``base_m``."""
        if t < 0.0:
            return AT_REST
        p = PathPoint(self.end_offset, 0.0, 0.0) if t >= self.duration_s else self._at(t)
        return p._replace(offset=p.offset + self.base_m) if self.base_m else p

    def spec(self) -> dict[str, Any]:
        """The JSON-able form: ``{"kind": ..., **params}`` (what the log records), with
        ``base_m`` when it is not 0."""
        base = {"base_m": self.base_m} if self.base_m else {}
        return {"kind": self.kind, **self.params, **base}

    def describe(self) -> str:
        """One line for messages: ``step size_m=0.01 dwell_s=2 reps=3``."""
        if self.kind == "pwl":
            parts = [f"{len(self.params['points'])} points"]
        else:
            parts = [f"{k}={v:g}" for k, v in self.params.items()]
        if self.base_m:
            parts.append(f"base_m={self.base_m:g}")
        return " ".join([self.kind, *parts])


def _positive(name: str, v: float) -> float:
    if not (math.isfinite(v) and v > 0.0):
        raise UsageError(f"reference: {name} must be a finite number > 0, got {v!r}")
    return v


def _nonnegative(name: str, v: float) -> float:
    if not (math.isfinite(v) and v >= 0.0):
        raise UsageError(f"reference: {name} must be a finite number >= 0, got {v!r}")
    return v


def _finite(name: str, v: float) -> float:
    if not math.isfinite(v):
        raise UsageError(f"reference: {name} must be a finite number, got {v!r}")
    return v


def _count(name: str, v: float) -> int:
    if not (v == int(v) and 1 <= v <= 1_000_000):
        raise UsageError(f"reference: {name} must be a whole number from 1, got {v!r}")
    return int(v)


def _move(distance: float, t: float, rise_s: float) -> PathPoint:
    """A move of ``distance`` begun ``t`` s ago: minimum-jerk over ``rise_s``, a jump if 0."""
    if rise_s == 0.0:
        return PathPoint(distance, 0.0, 0.0)
    s, ds, dds = minimum_jerk(t / rise_s)
    return PathPoint(distance * s, distance * ds / rise_s, distance * dds / rise_s**2)


def step(size_m: float, dwell_s: float, reps: int = 1, rise_s: float = 0.0) -> Trajectory:
    """ECP's step: to ``size_m``, dwell, back to 0, dwell, ``reps`` times."""
    size, dwell = _finite("size_m", size_m), _positive("dwell_s", dwell_s)
    reps, rise = _count("reps", reps), _nonnegative("rise_s", rise_s)
    if rise > dwell:
        raise UsageError(f"reference: rise_s {rise:g} s is longer than dwell_s {dwell:g} s")

    def at(t: float) -> PathPoint:
        tau = t % (2.0 * dwell)
        if tau < dwell:
            return _move(size, tau, rise)
        back = _move(-size, tau - dwell, rise)
        return PathPoint(size + back.offset, back.velocity, back.acceleration)

    params = {"size_m": size, "dwell_s": dwell, "reps": reps, "rise_s": rise}
    return Trajectory("step", params, 2.0 * dwell * reps, 0.0, at)


def move(size_m: float, rise_s: float, start_m: float = 0.0) -> Trajectory:
    """From ``start_m`` to ``size_m`` (offsets) along a minimum-jerk path over ``rise_s`` (0: a
    jump), then held there."""
    size, rise = _finite("size_m", size_m), _nonnegative("rise_s", rise_s)
    start = _finite("start_m", start_m)

    def at(t: float) -> PathPoint:
        p = _move(size - start, t, rise)
        return PathPoint(start + p.offset, p.velocity, p.acceleration)

    params = {"size_m": size, "rise_s": rise, "start_m": start}
    return Trajectory("move", params, rise, size, at)


def ramp(size_m: float, speed_m_s: float, dwell_s: float, reps: int = 1) -> Trajectory:
    """ECP's ramp: to ``size_m`` at ``speed_m_s``, dwell, back at that speed, dwell; ``reps``
    times."""
    size, speed = _finite("size_m", size_m), _positive("speed_m_s", speed_m_s)
    dwell, reps = _nonnegative("dwell_s", dwell_s), _count("reps", reps)
    if size == 0.0:
        raise UsageError("reference: a ramp's size_m must not be 0")
    t_move = abs(size) / speed
    period = 2.0 * (t_move + dwell)
    v = math.copysign(speed, size)

    def at(t: float) -> PathPoint:
        tau = t % period
        if tau < t_move:
            return PathPoint(v * tau, v, 0.0)
        if tau < t_move + dwell:
            return PathPoint(size, 0.0, 0.0)
        tau -= t_move + dwell
        if tau < t_move:
            return PathPoint(size - v * tau, -v, 0.0)
        return AT_REST

    params = {"size_m": size, "speed_m_s": speed, "dwell_s": dwell, "reps": reps}
    return Trajectory("ramp", params, period * reps, 0.0, at)


def sine(amplitude_m: float, freq_hz: float, cycles: int = 1) -> Trajectory:
    """``amplitude_m * sin(2 pi freq_hz t)`` for ``cycles`` periods."""
    a, f = _finite("amplitude_m", amplitude_m), _positive("freq_hz", freq_hz)
    cycles = _count("cycles", cycles)
    w = 2.0 * math.pi * f

    def at(t: float) -> PathPoint:
        s, c = math.sin(w * t), math.cos(w * t)
        return PathPoint(a * s, a * w * c, -a * w * w * s)

    params = {"amplitude_m": a, "freq_hz": f, "cycles": cycles}
    return Trajectory("sine", params, cycles / f, 0.0, at)


def chirp(amplitude_m: float, f0_hz: float, f1_hz: float, duration_s: float) -> Trajectory:
    """A linear chirp ``amplitude_m * sin(2 pi (f0 t + (f1 - f0) t^2 / (2 T)))`` over ``T``."""
    a, f0 = _finite("amplitude_m", amplitude_m), _positive("f0_hz", f0_hz)
    f1, T = _positive("f1_hz", f1_hz), _positive("duration_s", duration_s)
    rate = (f1 - f0) / T  # Hz/s

    def at(t: float) -> PathPoint:
        phase = 2.0 * math.pi * (f0 * t + 0.5 * rate * t * t)
        w = 2.0 * math.pi * (f0 + rate * t)
        dw = 2.0 * math.pi * rate
        s, c = math.sin(phase), math.cos(phase)
        return PathPoint(a * s, a * w * c, a * (dw * c - w * w * s))

    params = {"amplitude_m": a, "f0_hz": f0, "f1_hz": f1, "duration_s": T}
    return Trajectory("chirp", params, T, at(T).offset, at)


def pwl(points: list[tuple[float, float]] | list[list[float]]) -> Trajectory:
    """Straight lines between ``(time_s, offset_m)`` points; times from 0, increasing."""
    pts = [(float(t), float(x)) for t, x in points]
    if len(pts) < 2:
        raise UsageError(f"reference: a pwl needs at least 2 points, got {len(pts)}")
    if len(pts) > MAX_PWL_POINTS:
        raise UsageError(f"reference: a pwl of {len(pts)} points (at most {MAX_PWL_POINTS})")
    for i, (t, x) in enumerate(pts):
        if not (math.isfinite(t) and math.isfinite(x)):
            raise UsageError(f"reference: pwl point {i + 1} ({t!r}, {x!r}) is not finite")
        if i == 0 and t != 0.0:
            raise UsageError(f"reference: a pwl starts at time 0, its first point is at {t:g} s")
        if i and t <= pts[i - 1][0]:
            raise UsageError(
                f"reference: pwl times must increase; point {i + 1} at {t:g} s follows "
                f"{pts[i - 1][0]:g} s"
            )
    times = [t for t, _ in pts]

    def at(t: float) -> PathPoint:
        i = min(bisect.bisect_right(times, t), len(pts) - 1)
        (ta, xa), (tb, xb) = pts[i - 1], pts[i]
        v = (xb - xa) / (tb - ta)
        return PathPoint(xa + v * (t - ta), v, 0.0)

    return Trajectory("pwl", {"points": [list(p) for p in pts]}, times[-1], pts[-1][1], at)


def load_pwl(path: str | Path) -> Trajectory:
    """A pwl from a CSV file of ``time_s, offset_m`` rows (a header line is allowed; ``#``
    comments and blank lines are skipped)."""
    return pwl(read_pwl_points(path))


_KINDS: dict[str, Callable[..., Trajectory]] = {
    "step": step,
    "move": move,
    "ramp": ramp,
    "sine": sine,
    "chirp": chirp,
}
KINDS = (*_KINDS, "pwl")


def _keys_of(factory: Callable[..., Trajectory]) -> tuple[str, ...]:
    code = factory.__code__
    return code.co_varnames[: code.co_argcount]


def reference_from_spec(spec: Mapping[str, Any]) -> Trajectory:
    """A trajectory from its :meth:`Trajectory.spec` (as logged, or a TOML/JSON table)."""
    params = dict(spec)
    kind = params.pop("kind", None)
    base = params.pop("base_m", 0.0)
    if not (isinstance(base, int | float) and math.isfinite(base)):
        raise UsageError(f"reference: base_m must be a finite number, got {base!r}")
    if base:
        return replace(reference_from_spec(params | {"kind": kind}), base_m=float(base))
    if kind == "pwl":
        if set(params) != {"points"}:
            raise UsageError("reference: a pwl spec has exactly one key, 'points'")
        return pwl(params["points"])
    factory = _KINDS.get(str(kind))
    if factory is None:
        raise UsageError(f"reference: unknown kind {kind!r}; one of {', '.join(KINDS)}")
    keys = _keys_of(factory)
    unknown = sorted(set(params) - set(keys))
    if unknown:
        raise UsageError(
            f"reference: {kind} has no key {unknown[0]!r}; its keys are {', '.join(keys)}"
        )
    try:
        return factory(**{k: float(v) for k, v in params.items()})
    except TypeError:
        missing = [k for k in keys if k not in params]
        raise UsageError(f"reference: {kind} needs {', '.join(missing)}") from None
    except ValueError as e:
        raise UsageError(f"reference: {kind}: {e}") from None


def parse_reference(text: str) -> Trajectory:
    """A trajectory from the command line's ``KIND:key=value,...`` or ``pwl:file=PATH``, e.g.
    ``step:size_m=0.01,dwell_s=2,reps=3``; a JSON object (a logged spec) is read as well."""
    text = text.strip()
    if text.startswith("{"):
        try:
            return reference_from_spec(json.loads(text))
        except json.JSONDecodeError as e:
            raise UsageError(f"reference: not a JSON object: {e}") from None
    kind, _, rest = text.partition(":")
    items = [item for item in rest.split(",") if item.strip()]
    params: dict[str, str] = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq:
            raise UsageError(f"reference: expected key=value, got {item!r} (in {text!r})")
        params[key.strip()] = value.strip()
    if kind == "pwl":
        return load_pwl(pwl_file_of(text))
    if kind not in _KINDS:
        raise UsageError(
            f"reference: unknown kind {kind!r} in {text!r}; one of {', '.join(KINDS)} "
            "(e.g. step:size_m=0.01,dwell_s=2,reps=3)"
        )
    values: dict[str, Any] = {"kind": kind}
    for key, value in params.items():
        try:
            values[key] = float(value)
        except ValueError:
            raise UsageError(f"reference: {key}={value!r} is not a number") from None
    return reference_from_spec(values)


def _sampled(trajectory: Trajectory, rate_hz: float) -> list[PathPoint]:
    """The path at ``rate_hz`` from its start to its end (the end included)."""
    n = max(1, math.ceil(trajectory.duration_s * rate_hz))
    points = [trajectory.at(i / rate_hz) for i in range(n + 1)]
    return [*points, trajectory.at(trajectory.duration_s)]


def _reach(points: list[PathPoint]) -> tuple[float, float]:
    return min(0.0, *(p.offset for p in points)), max(0.0, *(p.offset for p in points))


def _feedforward(points: list[PathPoint], cfg: RigConfig) -> float:
    p = cfg.plant
    mass, viscous, coulomb = p.m1 + p.m2, p.sigma01 + p.sigma02, p.fc1 + p.fc2
    return max(
        abs(mass * r.acceleration + viscous * r.velocity) + (coulomb if r.velocity else 0.0)
        for r in points
    )


def reach_m(trajectory: Trajectory, rate_hz: float) -> tuple[float, float]:
    """The lowest and highest offsets of the path, sampled at ``rate_hz`` (and its end)."""
    return _reach(_sampled(trajectory, rate_hz))


def feedforward_force_n(trajectory: Trajectory, cfg: RigConfig) -> float:
    """The largest force the path itself needs, ``(m1 + m2) a + (sigma1 + sigma2) v`` plus both
    Coulomb levels while it moves, sampled at the control rate. A true step (``rise_s = 0``) has
    no finite one: 0 is returned for its jumps (the feedback alone moves the carts)."""
    return _feedforward(_sampled(trajectory, cfg.rate_hz), cfg)


def check_reference(trajectory: Trajectory, cfg: RigConfig, *, qdo: float | None = None) -> None:
    """Refuse (:class:`UsageError`) a trajectory that would take cart 2's or cart 1's set point
    within ``TRAVEL_MARGIN_M`` of the travel limits, or whose feed-forward needs more than
    ``FORCE_SHARE`` of the force limit. ``qdo`` is cart 2's set point it starts from (default the
    configured one)."""
    qdo = cfg.qdo if qdo is None else qdo
    points = _sampled(trajectory, cfg.rate_hz)  # once, for both checks
    lo, hi = _reach(points)
    s = cfg.safety
    tmin, tmax = s.travel_min_m + TRAVEL_MARGIN_M, s.travel_max_m - TRAVEL_MARGIN_M
    cart1 = (qdo - cfg.qdo) + cfg.qdi  # cart 1's centre set point when cart 2's is at qdo
    half_gap = 0.5 * cfg.plant.c
    for name, low, high in (
        ("cart 2's", qdo + lo, qdo + hi),
        ("cart 1's", cart1 + lo - half_gap, cart1 + hi + half_gap),
    ):
        if low < tmin or high > tmax:
            raise UsageError(
                f"reference {trajectory.describe()} would take {name} set point over "
                f"[{low:+.4f}, {high:+.4f}] m, outside the travel less a "
                f"{TRAVEL_MARGIN_M * 1e3:g} mm margin [{tmin:+.4f}, {tmax:+.4f}] m; nothing was "
                "moved. Lower the size or amplitude, or move setpoint.qdo."
            )
    need, limit = _feedforward(points, cfg), cfg.force_limit_n
    if need > FORCE_SHARE * limit:
        raise UsageError(
            f"reference {trajectory.describe()} needs {need:.2f} N to follow (inertia, viscous "
            f"and Coulomb friction along it), more than {FORCE_SHARE:.0%} of the force limit "
            f"{limit:g} N; nothing was moved. Lower the speed, frequency or size, or lengthen "
            "rise_s."
        )


__all__ = [
    "KINDS",
    "Trajectory",
    "check_reference",
    "chirp",
    "feedforward_force_n",
    "load_pwl",
    "move",
    "parse_reference",
    "pwl",
    "ramp",
    "reach_m",
    "reference_from_spec",
    "sine",
    "step",
]
