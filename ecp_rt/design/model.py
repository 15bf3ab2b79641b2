"""Backlash and friction laws of the paper (eq 2-10), scalar and allocation-free.

Conventions (eq 32-34): ``d = x1 - x4 = qi - qo + (a + b) + c/2`` is the backlash deflection; it is
0 at the centre of the gap, and cart 1 pushes cart 2 forward (T > 0) once ``d >= c/2``. ``T`` acts
as ``-T`` on cart 1 and ``+T`` on cart 2.
"""

from __future__ import annotations

import math


def deadzone_force(d: float, k: float, c: float) -> float:
    """Transmitted force of the dead-zone backlash model, eq 2/3 (N)."""
    half = 0.5 * c
    if d >= half:
        return k * (d - half)
    if d <= -half:
        return k * (d + half)
    return 0.0


def smooth_eta_scale(c: float, shape: str) -> float:
    """Half-width ``h`` of ``eta(d) = -h tanh(d/h)``: ``c`` for the paper's eq 5, ``c/2`` when
    matched.

    The paper's eq 5, ``eta = -c (1 - e^(-2d/c)) / (1 + e^(-2d/c)) = -c tanh(d/c)``, has asymptotes
    ``k (d -+ c)``: twice the gap of its own dead zone (eq 2), whose engaged force is ``k (d -+
    c/2)``. ``"matched"`` uses ``h = c/2`` so that both models agree once the contact is engaged.
    """
    if shape == "paper":
        return c
    if shape == "matched":
        return 0.5 * c
    raise ValueError(f"unknown smooth backlash shape {shape!r}; use 'paper' or 'matched'")


def smooth_force(d: float, k: float, h: float) -> float:
    """Transmitted force of the smooth backlash approximation, eq 4/5: ``k d - k h tanh(d/h)``
    (N)."""
    return k * (d - h * math.tanh(d / h))


def smooth_force_slope(d: float, k: float, h: float) -> float:
    """``dT/dd`` of the smooth approximation: ``k tanh(d/h)^2`` (N/m); zero at the centre of the
    gap."""
    t = math.tanh(d / h)
    return k * t * t


def coulomb_viscous_force(v: float, sigma0: float, fc: float) -> float:
    """Friction force of eq 6 while sliding (N); at ``v == 0`` it returns 0 (eq 7's sign(0) = 0).

    The simulator does not use this at rest: there, the friction force is whatever keeps the cart
    stuck, up to ``fc`` (Filippov solution); see :mod:`ecp_rt.plant.simulated`.
    """
    if v > 0.0:
        return sigma0 * v + fc
    if v < 0.0:
        return sigma0 * v - fc
    return 0.0


def dahl_rate(fd: float, v: float, sigma1: float, fc: float) -> float:
    """Time derivative of the Dahl friction state, eq 10: ``sigma1 v - sigma1 |v| fd / fc``
    (N/s)."""
    if fc <= 0.0:
        return 0.0
    return sigma1 * v * (1.0 - math.copysign(1.0, v) * fd / fc) if v != 0.0 else 0.0
