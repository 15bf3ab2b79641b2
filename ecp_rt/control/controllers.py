"""Controllers stepping at the loop rate: the paper's H-infinity output feedback and the PI
baseline.

``HinfController`` is the filter (eq 26) + regulator (eq 36) + attenuator (eq 25) as one object,
``tau = tau_d(xi) + u(xi)`` (eq 44). The filter is split into its linear part, the central
H-infinity controller matrix

    F = A + (B1 B1'/gamma^2 - B2 B2') P - L C,      L = Z C2' / n0  (gain on errors in metres),

which is discretized exactly (matrix exponential, zero-order hold over one period: stable at any
rate because F's own dynamics are integrated exactly, however stiff), and a nonlinear residual that
enters where the forces act (rows x2, x5) and is held over the period:

* backlash: the filter's law T(d) (dead zone by default, or the smooth eq 4/5) minus the design's
  linear coupling kc d;
* Coulomb friction: -Fc sign(xi2)/m1, -Fc sign(xi5)/m2 of eq 39, implicit and set-valued: the
  friction over the period is chosen in [-Fc, Fc] to stop an estimated velocity when it can
  (Filippov), so it neither chatters between samples nor lets a stuck cart look like a creeping one;
  with ``controller.filter_friction_law = "stiction"`` the range is the configured direction's
  levels, ``fs_ratio`` times wider while the filter holds the cart at rest;
* anti-windup: the filter is driven by the force actually applied (saturated), not the computed one;
  while unsaturated this is exactly the paper's filter.

``controller.integral = "measured"`` puts the integral of the measured cart-2 error in place of the
filter's xi3 in the control law (docs/design.md, section 6); ``controller.filter_init`` chooses
xi(0) = 0 (the paper) or a start from the first measured positions.

``nonlinear_terms=False`` drops backlash and friction from the filter (the paper's comparison,
"hinf-nominal"): the same P, Z and gains, a linear filter.

The hot path is plain Python on tuples (numpy's per-call overhead would dominate 5x5 products).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np
import scipy.linalg as sla

from ecp_rt.config import ControllerSection, RigConfig
from ecp_rt.control.contact_edges import ContactEdges, EdgeLearning
from ecp_rt.control.reference import Later, Path, PathPoint, SoftStart
from ecp_rt.design.hinf import HinfDesign
from ecp_rt.design.model import deadzone_force, smooth_eta_scale, smooth_force
from ecp_rt.errors import DesignError


class ControlOutput(NamedTuple):
    """One controller step: commanded and saturated force, its parts, and the filter state used."""

    tau_cmd: float  # N, tau_d + u before saturation
    tau: float  # N, saturated to the force limit: what goes to the amplifier
    tau_d: float  # N, regulator (eq 36)
    u: float  # N, attenuator (eq 25)
    xi: tuple[
        float, float, float, float, float
    ]  # state estimate the control law used (error coordinates);
    # x3 is the measured integral of x4 when controller.integral = "measured", else the filter's xi3
    ref: tuple[float, float] = (math.nan, math.nan)
    # m, the set points of cart 1 and cart 2 this step regulated to (NaN: the controller has none)


class Controller(Protocol):
    """What the loop needs from a controller."""

    name: str
    rate_hz: float

    def reset(self) -> None:
        """Return to the initial state (xi = 0, integrators empty)."""

    def step(self, y1: float, y2: float) -> ControlOutput:
        """Consume one sample of measured positions (m) and return the force for the coming
        period."""

    def set_reference(self, reference: Path | None) -> None:
        """Follow ``reference`` (cart 2's offsets from its set point, a trajectory) from the next
        step on; None holds the set point."""

    def reference_offset(self) -> float:
        """Cart 2's reference offset from its set point at the next step (m): where a reference
        set now must start to go on without a jump."""


def _clip(v: float, limit: float) -> float:
    return limit if v > limit else -limit if v < -limit else v


def _clip_to(v: float, lo: float, hi: float) -> float:
    return hi if v > hi else lo if v < lo else v


class FilterFriction(NamedTuple):
    """The friction accelerations (m/s^2) the filter allows one cart: ``(lo, hi)`` while it
    slides and while it is held at rest (friction below 0 opposes forward motion)."""

    sliding: tuple[float, float]
    held: tuple[float, float]


def filter_friction(fc: float, asym: float, ratio: float, mass: float, law: str) -> FilterFriction:
    """The filter's friction for a cart of mean Coulomb level ``fc`` (N, already scaled by
    ``controller.filter_friction_scale``) and ``mass``: ``law = "coulomb"`` ignores the asymmetry
    ``asym`` and the static ratio ``ratio`` (eq 39), ``"stiction"`` keeps both."""
    if law == "coulomb":
        asym, ratio = 0.0, 1.0
    forward, backward = fc * (1.0 + asym), fc * (1.0 - asym)  # the plant's law (plant.friction)
    return FilterFriction(
        (-forward / mass, backward / mass), (-ratio * forward / mass, ratio * backward / mass)
    )


def zoh_discretize(F: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``Phi = e^(F dt)`` and ``Gamma = int_0^dt e^(F s) ds`` from one augmented matrix
    exponential."""
    n = F.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = F
    M[:n, n:] = np.eye(n)
    E = sla.expm(M * dt)
    return E[:n, :n], E[:n, n:]


def _rows(M: np.ndarray) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(v) for v in row) for row in np.atleast_2d(M))


_SHAPES = {"Phi": (5, 5), "Gamma": (5, 5), "GammaL": (5, 2), "K_total": (1, 5)}


@dataclass(frozen=True)
class FilterCoefficients:
    """Everything numeric the discrete filter and control law step on, at one rate.

    ``Phi = e^(F dt)``, ``Gamma = int_0^dt e^(F s) ds``, ``GammaL = Gamma L`` (the filter gain
    over one period, on errors in metres) and ``K_total`` (``tau = -K_total xi``: K = B2'P plus
    the regulator's lambdas). The step itself is plain float arithmetic on these numbers, and the
    daemon logs them, so replay steps on the very numbers the run used whatever numpy/scipy build
    would recompute them with.
    """

    rate_hz: float
    Phi: np.ndarray
    Gamma: np.ndarray
    GammaL: np.ndarray
    K_total: np.ndarray

    @property
    def spectral_radius(self) -> float:
        """Largest |eigenvalue| of Phi: below 1 for a stable discrete filter."""
        return float(np.max(np.abs(np.linalg.eigvals(self.Phi))))

    def check(self, where: str) -> None:
        """Raise :class:`DesignError` unless the shapes are right, all entries finite and Phi
        stable."""
        for name, shape in _SHAPES.items():
            a = getattr(self, name)
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise DesignError(
                    f"{where}: filter coefficient {name} must be a finite {shape[0]}x{shape[1]} "
                    f"matrix, got {a.shape}"
                )
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise DesignError(f"{where}: filter rate {self.rate_hz!r} Hz is not a positive number")
        if self.spectral_radius >= 1.0:
            raise DesignError(
                f"{where}: the discretized filter at {self.rate_hz:g} Hz is not stable (spectral "
                "radius of "
                f"e^(F dt) = {self.spectral_radius:.6g}). The central controller is unstable for "
                "this design; "
                "raise gamma (--gamma-factor) or change the weights."
            )


def regulator_gains(ctl: ControllerSection) -> tuple[float, float, float, float, float]:
    """The regulator's gains on xi (eq 36, ``tau_d = -lambda . xi``) from the ``[controller]``
    section."""
    return (0.0, 0.0, ctl.lambda1, ctl.lambda2, ctl.lambda3)


def filter_coefficients(design: HinfDesign, cfg: RigConfig, rate_hz: float) -> FilterCoefficients:
    """The filter and gains of ``design`` discretized at ``rate_hz``; :class:`DesignError` if
    unstable."""
    m = design.model
    gain_lambda = np.array([regulator_gains(cfg.controller)])
    C = m.C2 * m.noise_level_m  # unnormalized: picks x1, x4
    L = design.L
    F = m.A + (m.B1 @ m.B1.T / design.gamma**2 - m.B2 @ m.B2.T) @ design.P - L @ C
    Phi, Gam = zoh_discretize(F, 1.0 / rate_hz)
    coeffs = FilterCoefficients(float(rate_hz), Phi, Gam, Gam @ L, design.K + gain_lambda)
    coeffs.check(f"F's eigenvalues {np.round(np.linalg.eigvals(F), 3)}")
    return coeffs


class HinfController:
    """Discrete-time H-infinity output feedback of eq 25, 26, 36, 44 at a fixed rate.

    ``coefficients`` (from a run log) replaces the discretization of ``design``; it must be for
    the controller's rate.
    """

    def __init__(
        self,
        design: HinfDesign,
        cfg: RigConfig,
        *,
        nonlinear_terms: bool = True,
        rate_hz: float | None = None,
        coefficients: FilterCoefficients | None = None,
    ) -> None:
        self.name = "hinf" if nonlinear_terms else "hinf-nominal"
        self.rate_hz = float(rate_hz if rate_hz is not None else cfg.rate_hz)
        self.nonlinear_terms = nonlinear_terms
        self.design = design
        plant = cfg.plant
        ctl = cfg.controller
        if coefficients is None:
            coefficients = filter_coefficients(design, cfg, self.rate_hz)
        elif coefficients.rate_hz != self.rate_hz:
            raise DesignError(
                f"filter coefficients for {coefficients.rate_hz:g} Hz given to a controller at "
                f"{self.rate_hz:g} Hz"
            )
        self.coefficients = coefficients
        Phi, Gam = coefficients.Phi, coefficients.Gamma
        self.qdi, self.qdo = cfg.qdi, cfg.qdo
        self.force_limit = cfg.force_limit_n
        # One row of coefficients per state: [Phi | Gamma L | Gamma e2 | Gamma e5] applied to
        # (xi, e1, e4, a2, a5), where a2, a5 are accelerations held on x2 and x5 over the period.
        self._update = _rows(np.hstack([Phi, coefficients.GammaL, Gam[:, [1, 4]]]))
        self._g2 = tuple(float(v) for v in Gam[:, 1])
        self._g5 = tuple(float(v) for v in Gam[:, 4])
        self._k = tuple(float(v) for v in coefficients.K_total[0])
        self._kl = regulator_gains(ctl)
        self._kc = design.model.coupling_stiffness
        self._k_spring = plant.k
        self._m1, self._m2 = plant.m1, plant.m2
        self._backlash: Callable[[float, float, float], float]
        if ctl.filter_backlash == "deadzone":
            self._backlash, self._bl_param = deadzone_force, plant.c
        else:
            self._backlash, self._bl_param = (
                smooth_force,
                smooth_eta_scale(plant.c, cfg.design.smooth_backlash),
            )
        scale, law = ctl.filter_friction_scale, ctl.filter_friction_law
        self._friction = (
            filter_friction(plant.fc1 * scale, plant.fc_asym1, plant.fs_ratio1, plant.m1, law),
            filter_friction(plant.fc2 * scale, plant.fc_asym2, plant.fs_ratio2, plant.m2, law),
        )
        self._measured_integral = ctl.integral == "measured"
        self._init_from_measurement = ctl.filter_init == "measurement"
        self._seek_contact = ctl.cart1_setpoint == "contact"
        self._fraction = ctl.contact_fraction
        self._believed_half_gap = 0.5 * plant.c
        centre = cfg.qdi - cfg.qdo  # the believed centre of the gap, as a deflection y1 - y2
        self._edges = ContactEdges(
            centre - 0.5 * plant.c, centre + 0.5 * plant.c, plant.fc2 / plant.k, EdgeLearning()
        )
        self._learn_edges = self._seek_contact and ctl.contact_learn_edges
        self._hysteresis = ctl.contact_hysteresis_m
        self._crossing_s = ctl.contact_crossing_s
        self._ramp_s = ctl.setpoint_ramp_s
        self._deadband = ctl.integral_deadband_m
        self._reset_on_crossing = self._measured_integral and ctl.integral_reset_on_crossing
        self._sigma1, self._sigma2 = plant.sigma01, plant.sigma02
        self._dt = 1.0 / self.rate_hz
        self._reference: Path | None = None
        self._reference_start_s = 0.0
        self.reset()

    def set_reference(self, reference: Path | None) -> None:
        """Follow ``reference`` (cart 2's offsets from its set point) from the next step on, or
        from the end of the soft start if that is later; None holds the set point. A reference
        replaced mid-path is left at once (the new one starts from offset 0)."""
        self._reference = reference
        self._reference_start_s = max(self._n * self._dt, self._ramp_s)
        if not self._init_pending:
            self._follow(self._soft)

    def reference_offset(self) -> float:
        """The reference's offset from cart 2's set point (m, the soft start's not included) when
        one set now would begin (:meth:`set_reference`): where a new one must start to go on
        without a jump."""
        ref = self._reference
        if ref is None:
            return 0.0
        return ref.at(max(self._n * self._dt, self._ramp_s) - self._reference_start_s).offset

    def _follow(self, soft: SoftStart) -> None:
        """The path to regulate to: the soft start, then the reference if there is one."""
        self._soft = soft
        ref = self._reference
        self._path: Path = soft if ref is None else Later(soft, ref, self._reference_start_s)

    def reset(self) -> None:
        """Filter state back to xi(0) = 0 (or to the first measurement, see controller.filter_init),
        integral emptied; the reference starts again after the soft start."""
        self._xi = [0.0, 0.0, 0.0, 0.0, 0.0]
        self._integral = 0.0
        self._held = (True, True)  # each cart held at rest by the filter's friction
        self._init_pending = True
        self._side = 0.0  # cart 1's set point: qdi + side * c/2 (0: the centre)
        self._shift = 0.0  # cart 1's set point offset from the centre now (m)
        self._crossing = SoftStart(0.0, 0.0)  # the set point's path across the gap
        self._crossing_n = 0
        self._n = 0  # samples since the first
        self._reference_start_s = self._ramp_s
        self._follow(SoftStart(0.0, 0.0))  # the soft start is set at the first sample
        self._last_e4 = 0.0
        self._edges.reset()
        self._targets = self._target_shifts()

    def _target_shifts(self) -> dict[float, float]:
        """:meth:`_target_shift` of each side, for the current edges."""
        return {side: self._target_shift(side) for side in (1.0, -1.0, 0.0)}

    def _target_shift(self, side: float) -> float:
        """Cart 1's set point on ``side`` (+1, -1; 0 parks it) as an offset from the believed
        centre of the gap: ``side * contact_fraction * c/2``, but never nearer to an edge learned
        from cart 2's starts (``controller.contact_learn_edges``) than ``1 - contact_fraction`` of
        the learned half-gap or of the believed one, whichever is smaller. With the believed edges
        the limit is the offset itself; on a rig whose gap is smaller than configured it keeps
        cart 1 off the spring, and a larger gap learned on one side leaves the other side's set
        point where it was."""
        edges = self._edges
        centre = self.qdi - self.qdo
        inside = (1.0 - self._fraction) * min(edges.half_gap, self._believed_half_gap)
        point = centre + side * self._fraction * self._believed_half_gap
        return min(max(point, edges.lower + inside), edges.upper - inside) - centre

    def _contact_shift(self, e4: float, ref: PathPoint, learned: bool) -> float:
        """With ``cart1_setpoint = "contact"``: cart 1's set point offset from the centre of the
        gap, :meth:`_target_shift` of the side. The side (+1, -1) is the one from which cart 1
        pushes cart 2: at the first sample, toward the set point; while the reference moves, along
        it; else from the sign of cart 2's error ``e4`` (to the reference), with hysteresis.
        Within the integral's dead band cart 1 parks at the centre (side 0), off the spring, and
        the integral is emptied: no force is needed to hold cart 2, and a disturbance on cart 1
        does not reach it. It stays parked until cart 2 is the hysteresis beyond the dead band
        (encoder noise at the dead band's edge must not make it hop). A change of side, or of the
        side's set point when an edge has just been ``learned``, moves the set point along a
        minimum-jerk path in ``contact_crossing_s``, and the filter's x1 with it.
        """
        side = self._side
        if self._n == 1:  # the first sample: the soft start begins at cart 2, so e4 is 0 here
            new = 1.0 if e4 + ref.offset <= 0.0 else -1.0
        elif ref.velocity:
            new = 1.0 if ref.velocity > 0.0 else -1.0
        elif abs(e4) <= self._deadband + (self._hysteresis if side == 0.0 else 0.0):
            new = 0.0
            self._integral = 0.0
        elif abs(e4) > self._hysteresis:
            new = 1.0 if e4 < 0.0 else -1.0
        else:
            new = side
        if learned:
            self._targets = self._target_shifts()
        target = self._targets[new]
        if self._n == 1:  # the filter starts in the coordinates of its first side
            self._side, self._shift = new, target
        elif new != side or learned:
            self._side = new
            self._crossing = SoftStart(self._shift - target, self._crossing_s)
            self._crossing_n = 0
        shift = target + self._crossing.at(self._crossing_n * self._dt).offset
        self._crossing_n += 1
        self._xi[0] -= shift - self._shift
        self._shift = shift
        return shift

    @property
    def xi(self) -> tuple[float, ...]:
        """The current filter state (error coordinates, SI)."""
        return tuple(self._xi)

    def step(self, y1: float, y2: float) -> ControlOutput:
        """Force for the coming period from the positions measured now; then advance the filter one
        period."""
        if self._init_pending:  # the soft start begins where cart 2 is
            self._follow(SoftStart(y2 - self.qdo, self._ramp_s))
        ref = self._path.at(self._n * self._dt)
        self._n += 1
        e4 = y2 - self.qdo - ref.offset
        learned = self._learn_edges and self._edges.observe(y1, y2)
        shift = self._contact_shift(e4, ref, learned) if self._seek_contact else 0.0
        e1 = y1 - self.qdi - shift - ref.offset
        if self._init_pending:
            self._init_pending = False
            if self._init_from_measurement:
                self._xi[0], self._xi[3] = e1, e4
        x1, x2, x3, x4, x5 = self._xi
        k = self._k
        tau_model = -(k[0] * x1 + k[1] * x2 + k[2] * x3 + k[3] * x4 + k[4] * x5)  # what F assumes
        if self._reset_on_crossing and e4 * self._last_e4 < 0.0:
            self._integral = 0.0  # cart 2 crossed its reference: the old push is spent
        self._last_e4 = e4
        x3u = self._integral if self._measured_integral else x3  # the x3 the control law uses
        # feed-forward of the reference: both carts' inertia and viscous friction along it
        m1, m2 = self._m1, self._m2
        tau_ff = (m1 + m2) * ref.acceleration + (self._sigma1 + self._sigma2) * ref.velocity
        tau_cmd = tau_model - k[2] * (x3u - x3) + tau_ff
        kl = self._kl
        tau_d = -(kl[2] * x3u + kl[3] * x4 + kl[4] * x5)
        tau = _clip(tau_cmd, self.force_limit)
        if (
            self._measured_integral
            and abs(e4) > self._deadband
            and (tau == tau_cmd or (tau_cmd > 0) != (e4 < 0))
        ):
            # rectangle rule; frozen within the dead band and while saturated and winding up
            self._integral = x3u + e4 * self._dt
        # Residual accelerations on x2 and x5 over the coming period (zero-order hold): the force
        # F does not assume, the reference's own motion (the states are errors to it), and ...
        a2 = (tau - tau_model - self._sigma1 * ref.velocity) / m1 - ref.acceleration
        a5 = -self._sigma2 * ref.velocity / m2 - ref.acceleration
        if self.nonlinear_terms:  # ... the nonlinear forces
            d = x1 - x4 + shift  # the deflection from the centre of the gap
            # T(d) minus the design model's spring, linear about cart 1's set point
            backlash = self._backlash(d, self._k_spring, self._bl_param) - self._kc * (d - shift)
            a2 -= backlash / m1
            a5 += backlash / m2
        nxt = [
            p1 * x1 + p2 * x2 + p3 * x3 + p4 * x4 + p5 * x5 + l1 * e1 + l4 * e4 + b2 * a2 + b5 * a5
            for p1, p2, p3, p4, p5, l1, l4, b2, b5 in self._update
        ]
        if self.nonlinear_terms:
            # Dry friction, implicit and set-valued (Filippov): over the period each cart's
            # friction acceleration f_j in its range (FilterFriction: the held one if the cart
            # was held at rest over the last period) is chosen so that its next velocity (the
            # reference's plus the error's) is zero when the friction can hold it, else friction
            # is at the sliding end of its range and opposes the predicted velocity.
            fr1, fr2 = self._friction
            lo2, hi2 = fr1.held if self._held[0] else fr1.sliding
            lo5, hi5 = fr2.held if self._held[1] else fr2.sliding
            g2, g5 = self._g2, self._g5
            v_ref = self._path.at(self._n * self._dt).velocity
            f2 = f5 = 0.0
            for _ in range(2):
                v2 = v_ref + nxt[1] + g2[1] * f2 + g5[1] * f5
                f2 = _clip_to(f2 - v2 / g2[1], lo2, hi2)
                v5 = v_ref + nxt[4] + g2[4] * f2 + g5[4] * f5
                f5 = _clip_to(f5 - v5 / g5[4], lo5, hi5)
            self._held = (lo2 < f2 < hi2, lo5 < f5 < hi5)
            if f2 or f5:
                nxt = [v + b2 * f2 + b5 * f5 for v, b2, b5 in zip(nxt, g2, g5)]
        self._xi = nxt
        return ControlOutput(
            tau_cmd,
            tau,
            tau_d,
            tau_cmd - tau_d,
            (x1, x2, x3u, x4, x5),
            (self.qdi + shift + ref.offset, self.qdo + ref.offset),
        )


class _Cart2Baseline:
    """What the baselines share: cart 2's set point and reference, the rate, the force limit."""

    def __init__(self, name: str, cfg: RigConfig, rate_hz: float | None) -> None:
        self.name = name
        self.rate_hz = float(rate_hz if rate_hz is not None else cfg.rate_hz)
        self.qdo = cfg.qdo
        self.force_limit = cfg.force_limit_n
        self._dt = 1.0 / self.rate_hz
        self._reference: Path = _HOLD
        self._reference_start_s = 0.0
        self._n = 0

    def set_reference(self, reference: Path | None) -> None:
        """Follow ``reference`` (cart 2's offsets from its set point) from the next step on; None
        holds the set point."""
        self._reference = _HOLD if reference is None else reference
        self._reference_start_s = self._n * self._dt

    def reference_offset(self) -> float:
        """Cart 2's reference offset from its set point at the next step (m)."""
        return self._reference.at(self._n * self._dt - self._reference_start_s).offset

    def _target(self) -> float:
        """Cart 2's set point for this step (m); advances the step count."""
        r = self.qdo + self._reference.at(self._n * self._dt - self._reference_start_s).offset
        self._n += 1
        return r


_HOLD = SoftStart(0.0, 0.0)  # the path of a set point held: at rest at offset 0


class PIController(_Cart2Baseline):
    """The paper's PI baseline (section 4.4): ``tau = -kp x4 - ki int x4``, positions only, no
    filter."""

    def __init__(self, cfg: RigConfig, rate_hz: float | None = None) -> None:
        super().__init__("pi-paper", cfg, rate_hz)
        self.kp, self.ki = cfg.pi.kp, cfg.pi.ki
        self.reset()

    def reset(self) -> None:
        """Empty the integrator; the reference starts again."""
        self._integral = 0.0
        self._n = 0

    def step(self, y1: float, y2: float) -> ControlOutput:
        """Force from the measured cart-2 error; the integrator is advanced after use (rectangle
        rule)."""
        r2 = self._target()
        e4 = y2 - r2
        integral = self._integral
        tau_cmd = -self.kp * e4 - self.ki * integral
        tau = _clip(tau_cmd, self.force_limit)
        # integrate unless saturated and winding further
        if tau == tau_cmd or (tau_cmd > 0) != (e4 < 0):
            self._integral = integral + e4 * self._dt
        return ControlOutput(
            tau_cmd, tau, tau_cmd, 0.0, (0.0, 0.0, integral, e4, 0.0), (math.nan, r2)
        )


class PIDController(_Cart2Baseline):
    """A tuned PID on cart 2's measured position, the lab's usual baseline.

    ``tau = -(kp e + ki int e + kd v)`` with ``e = y2 - r2`` (cart 2's set point, with its
    reference); ``v`` is cart 2's velocity from the position difference through a first-order
    low-pass at ``pid.velocity_filter_hz`` (no derivative kick: it acts on the measurement only).
    Anti-windup: the integral stops while the force saturates and the error would wind it further.
    The force limit is the actuator's.
    """

    def __init__(self, cfg: RigConfig, rate_hz: float | None = None) -> None:
        super().__init__("pid", cfg, rate_hz)
        pid = cfg.pid
        self.kp, self.ki, self.kd = pid.kp, pid.ki, pid.kd
        self._alpha = math.exp(-2.0 * math.pi * pid.velocity_filter_hz * self._dt)
        self.reset()

    def reset(self) -> None:
        """Empty the integrator and forget the previous sample; the reference starts again."""
        self._integral = 0.0
        self._v = 0.0
        self._last: float | None = None
        self._n = 0

    def step(self, y1: float, y2: float) -> ControlOutput:
        """Force from the measured cart-2 position; integral and velocity advanced after use."""
        r2 = self._target()
        e4 = y2 - r2
        if self._last is not None:
            raw = (y2 - self._last) / self._dt
            self._v = self._alpha * self._v + (1.0 - self._alpha) * raw
        self._last = y2
        integral = self._integral
        tau_cmd = -(self.kp * e4 + self.ki * integral + self.kd * self._v)
        tau = _clip(tau_cmd, self.force_limit)
        if tau == tau_cmd or (tau_cmd > 0) != (e4 < 0):
            self._integral = integral + e4 * self._dt
        return ControlOutput(
            tau_cmd, tau, tau_cmd, 0.0, (0.0, 0.0, integral, e4, self._v), (math.nan, r2)
        )
