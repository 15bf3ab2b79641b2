"""The grey-box, output-error fit of the plant to identification logs (``ecp-rt identify fit``).

Each segment of each log (:mod:`ecp_rt.ident.logs`: it starts with both carts at rest) is simulated
with the project's own plant (:class:`~ecp_rt.plant.simulated.SimulatedPlant`: dead-zone backlash,
Coulomb and viscous friction, exact steps) from the measured positions, driven by the logged
amplifier command held over each period, with the rig's force scale and the log's added mass. The
residuals are the measured minus simulated positions of both carts, in encoder counts;
``scipy.optimize.least_squares`` (trust-region reflective, bounds, soft-L1 loss) adjusts the ten
parameters from starting values found by closed forms (:mod:`ecp_rt.ident.starts`).

A piece that does not start at rest starts from the smoothed measured state, whose velocities are
estimates with errors of about 0.17 mm/s; over a quarter of a second such an error moves a
free cart by several counts, more than any parameter of interest. The fit therefore disregards
each such piece's residuals along the directions in which its start velocities move them (the
piece's start-velocity sensitivities, by central differences at the start of each stage of the
fit; separable least squares, the start velocities eliminated), so the estimates do not inherit
the smoother's errors.

Model extensions (:data:`EXTENSIONS`): the plain model leaves out physics a rig may have (the
amplifier's lag, a static friction level above the Coulomb level, Coulomb levels that differ by
direction, cart 1's Stribeck velocity once the static level is in). When the plain model does not
explain the logs (:mod:`ecp_rt.ident.diagnostics`) the fit tries each extension from the plain
estimates, started where it leaves the model as it was (no lag, a ratio of 1, no asymmetry, the
configured Stribeck velocity; nudged inside a bound), and keeps, one at a time, the one that lowers
the leave-one-piece-out prediction error most, as long as it lowers it by at least
:data:`SELECTION_GAIN` (with ``--hold-out`` the held-out logs' error counts too); a model that
explains the logs is never extended. The lag is simulated as its exact period mean of the held
command (the amplifier's state carried across periods) fed to the plain plant, which keeps the
plant's exact steps; against the plant's own lag (``plant.amp_lag_s``) this is within a count
(tests/test_identify_extensions.py measures it).

Uncertainty: the residuals of one piece are correlated in time (its start state's error runs
through all of them), those of different pieces are not (no sample is a residual of one piece and
part of another's start). The covariance is therefore the cluster jackknife with the pieces as
clusters (CR3): each piece's influence is how far the estimates move when it is left out, one
Gauss-Newton step ``(A - A_g)^-1 g_g``, and the covariance is ``(G-1)/G`` times the sum of the
influences' outer products (``J`` and the residuals as ``least_squares`` scales them for the
soft-L1 loss, so ``g_g`` is the piece's share of the loss's gradient). Unlike the plain sandwich
it does not understate the spread of a parameter that rests on a few pieces (the added-mass
chirp's, the contact edges'). Few pieces also make the variance estimate itself uncertain, so a
95 % interval is ``t(0.975, G* - 1)`` standard errors with ``G*`` the parameter's effective
number of pieces, ``(sum c_g)^2 / sum c_g^2`` over the pieces' squared influences ``c_g`` (``G``
when all weigh alike, 1 when one piece carries it all). The command's transport delay is the
log's (0 samples on the sim board, 1 over a link).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import scipy.optimize as so
import scipy.signal as sig
import scipy.stats as st

from ecp_rt.config import RigConfig, unit_of
from ecp_rt.ident.diagnostics import Diagnosis, diagnose
from ecp_rt.ident.experiments import EXPERIMENTS
from ecp_rt.ident.logs import ExperimentLog, IdentificationError, Segment
from ecp_rt.plant.simulated import SimulatedPlant

PARAMS = ("m1", "m2", "sigma01", "sigma02", "fc1", "fc2", "k", "c", "ab", "force_scale")
UNITS = {p: unit_of("plant", p) for p in PARAMS}
_AB_UNIT = 1e-3  # ab is fitted in millimetres (either sign, may be 0: not a ratio of a start)
LOSS_SCALE_COUNTS = 3.0  # the soft-L1 loss turns linear beyond this residual
DIFF_STEP = 1e-4  # forward-difference step, relative to the scaled parameter
COARSE_STRIDE = 3  # the first stage of the fit uses every this-many-th piece
LEVERAGE_MARGIN = 1e-9  # a piece whose leverage is within this of 1 alone determines a parameter
START_SPEED_STEP_M_S = 2e-4  # step of the start-velocity sensitivities (the smoother's error)
BOUND_MARGIN = 1e-6  # a scaled estimate this close to a bound of the fit lies on it
# Physically plausible values for an ECP-210 class rig (SI): an estimate outside is refused. ab
# (the encoder zero's offset, either sign) is bounded by the travel instead (bounds()).
PLAUSIBLE: dict[str, tuple[float, float]] = {
    "m1": (0.2, 10.0),
    "m2": (0.2, 10.0),
    "sigma01": (0.0, 50.0),
    "sigma02": (0.0, 50.0),
    "fc1": (0.0, 5.0),
    "fc2": (0.0, 5.0),
    "k": (20.0, 2e4),
    "c": (1e-3, 0.05),
    "force_scale": (0.3, 3.0),
}


@dataclass(frozen=True)
class Extension:
    """Physics the plain model leaves out, as parameters the fit can add (``[plant]`` keys)."""

    name: str
    params: tuple[str, ...]
    off: tuple[float | None, ...]  # SI: the values that leave the model as it was (None: as the
    # logs' configuration has it)
    unit: float  # the fit works in value / unit
    limits: tuple[float, float]  # SI, the fit's bounds for each of them
    meaning: str
    requires: str | None = None  # the extension without which these parameters do nothing

    def starts(self, plant: Any) -> tuple[float, ...]:
        """Where the fit starts the parameters: where they leave the model as it was (so that
        the model with them cannot end worse than the one without), moved inside the limits by
        START_NUDGE of their span when that lies on one (the solver starts strictly inside).
        ``plant``: the logs' ``[plant]`` section, for the values it configures."""
        lo, hi = self.limits
        nudge = START_NUDGE * (hi - lo)
        values = (getattr(plant, p) if v is None else v for p, v in zip(self.params, self.off))
        return tuple(min(max(v, lo + nudge), hi - nudge) for v in values)


START_NUDGE = 0.01  # an extension that starts on a bound starts this fraction of its range inside
EXTENSIONS: dict[str, Extension] = {
    e.name: e
    for e in (
        Extension("lag", ("amp_lag_s",), (0.0,), 1e-3, (0.0, 5e-3), "the amplifier's lag"),
        Extension(
            "static",
            ("fs_ratio1", "fs_ratio2"),
            (1.0, 1.0),
            1.0,
            (1.0, 3.0),
            "static over Coulomb friction, at the configured Stribeck velocities",
        ),
        Extension(
            "asymmetry",
            ("fc_asym1", "fc_asym2"),
            (0.0, 0.0),
            0.1,
            (-0.5, 0.5),
            "Coulomb levels that differ by direction",
        ),
        Extension(
            "stribeck",
            ("stribeck_v1",),
            (None,),
            1e-3,
            (0.5e-3, 30e-3),
            "cart 1's Stribeck velocity (cart 2's stays as configured)",
            requires="static",
        ),
    )
}
EXTENSION_UNITS = {p: unit_of("plant", p) for e in EXTENSIONS.values() for p in e.params}
SELECTION_GAIN = 0.05  # an extension is kept if it lowers the prediction error by this fraction


def missing_requirement(extensions: tuple[str, ...]) -> str | None:
    """Why the model ``extensions`` (names in EXTENSIONS) cannot be fitted, or None."""
    for name in extensions:
        needs = EXTENSIONS[name].requires
        if needs is not None and needs not in extensions:
            return f"the extension {name} needs {needs} too ({EXTENSIONS[name].meaning})"
    return None


def extension_of(p: str) -> Extension:
    """The extension that adds parameter ``p``."""
    return next(e for e in EXTENSIONS.values() if p in e.params)


def unit_label(p: str) -> str:
    """The unit of a fitted parameter, plain or extension."""
    return UNITS.get(p) or EXTENSION_UNITS[p]


def value_limits(p: str) -> tuple[float, float]:
    """The values a fitted parameter can take in a configuration (SI): ab of either sign, the
    plain model's others above 0, an extension's within its limits."""
    if p == "ab":
        return (-math.inf, math.inf)
    if p in PARAMS:
        return (1e-9, math.inf)
    return extension_of(p).limits


@dataclass(frozen=True)
class Candidate:
    """A model the fit tried while choosing extensions, and how well it predicts."""

    extensions: tuple[str, ...]
    prediction_error: float  # the leave-one-piece-out (and held-out) soft-L1 loss, counts^2
    usable: bool
    chosen: bool = False

    def as_dict(self) -> dict[str, Any]:
        """For ``--json``."""
        return {
            "extensions": list(self.extensions),
            "prediction_error": self.prediction_error,
            "usable": self.usable,
            "chosen": self.chosen,
        }


@dataclass
class FitResult:
    """The estimates and how well they are known (SI)."""

    values: dict[str, float]
    ci95: dict[str, float]  # half-widths of the 95 % intervals
    effective_pieces: dict[str, float]  # G*: the pieces each interval effectively rests on
    correlation: np.ndarray  # in the order of ``params``
    start: dict[str, float]
    residual_rms_counts: dict[str, float]  # per log path
    held_out_rms_counts: dict[str, float] = field(default_factory=dict)
    delay_samples: dict[str, int] = field(default_factory=dict)  # per log path: the command's delay
    cost: float = 0.0
    converged: bool = True  # False: the solver stopped at its evaluation limit
    problems: list[str] = field(default_factory=list)  # why the estimates must not be used
    diagnosis: Diagnosis | None = None  # does the model explain the logs (ecp_rt.ident.diagnostics)
    evaluations: int = 0
    segments: int = 0
    wall_s: float = 0.0
    extensions: tuple[str, ...] = ()  # the EXTENSIONS in the model, in the order they were chosen
    prediction_error: float = math.nan  # what the choice of extensions compares (Candidate)
    candidates: list[Candidate] = field(default_factory=list)  # every model tried
    # the model term of each interval (added in quadrature; empty when the model explains the
    # logs): how far the estimate moved between this model and the nearest other one tried
    model_term: dict[str, float] = field(default_factory=dict)
    # why some intervals say nothing of the uncertainty (wide_interval_warnings)
    interval_warnings: list[str] = field(default_factory=list)

    @property
    def params(self) -> tuple[str, ...]:
        """The fitted parameters: the plain model's, then the extensions'."""
        return model_params(self.extensions)

    def strong_correlations(self, threshold: float = 0.95) -> list[tuple[str, str, float]]:
        """Parameter pairs correlated beyond ``threshold``, and always mass vs force scale."""
        out = []
        params = self.params
        for i, a in enumerate(params):
            for j in range(i + 1, len(params)):
                b, r = params[j], float(self.correlation[i, j])
                if abs(r) >= threshold or {a, b} == {"m1", "force_scale"}:
                    out.append((a, b, r))
        return out

    def as_dict(self) -> dict[str, Any]:
        """For ``--json``."""
        return {
            "values": self.values,
            "ci95": self.ci95,
            "effective_pieces": self.effective_pieces,
            "units": {p: unit_label(p) for p in self.params},
            "start": self.start,
            "extensions": list(self.extensions),
            "prediction_error": self.prediction_error,
            "candidates": [c.as_dict() for c in self.candidates],
            "model_term": self.model_term,
            "interval_warnings": self.interval_warnings,
            "correlations": [{"a": a, "b": b, "r": r} for a, b, r in self.strong_correlations()],
            "residual_rms_counts": self.residual_rms_counts,
            "held_out_rms_counts": self.held_out_rms_counts,
            "delay_samples": self.delay_samples,
            "cost": self.cost,
            "converged": self.converged,
            "usable": not self.problems,
            "problems": self.problems,
            "diagnosis": self.diagnosis.as_dict() if self.diagnosis is not None else None,
            "evaluations": self.evaluations,
            "segments": self.segments,
            "wall_s": self.wall_s,
        }


def model_params(extensions: tuple[str, ...]) -> tuple[str, ...]:
    """The parameters of the plain model with ``extensions`` (names in EXTENSIONS)."""
    return PARAMS + tuple(p for name in extensions for p in EXTENSIONS[name].params)


def scale_of(p: str, start: dict[str, float]) -> float:
    """What the fit divides ``p`` by: its start for a positive plain parameter, a fixed unit for
    ab (either sign) and for the extensions (which may start at 0)."""
    if p == "ab":
        return _AB_UNIT
    if p in PARAMS:
        return start[p]
    return extension_of(p).unit


def check_identifiable(logs: list[ExperimentLog]) -> None:
    """Refuse logs that cannot determine every parameter, naming the parameters and the
    experiments to add."""
    covered = {p for log in logs for p in log.identifies}
    missing = [p for p in PARAMS if p not in covered and p != "force_scale"]
    if missing:
        needed = sorted({e.name for e in EXPERIMENTS.values() if set(e.identifies) & set(missing)})
        raise IdentificationError(
            f"the logs do not determine {', '.join(missing)}: add "
            + " and ".join(f"`ecp-rt identify run {n}`" for n in needed)
        )
    masses = {log.added_mass_kg for log in logs if "m1" in log.identifies}
    if len(masses) < 2:
        raise IdentificationError(
            "cart 1's mass and the amplifier's force scale cannot be separated from these logs "
            "(the same force moves m1 / force_scale): add the chirp again with a known mass on "
            "cart 1, `ecp-rt identify run chirp --added-mass-kg M` (the rig's brass weights)"
        )


def plant_config(base: RigConfig, values: dict[str, float], added_mass_kg: float) -> RigConfig:
    """The configuration that simulates a log's rig with ``values``: exact dead zone and Coulomb
    friction, no noise, the added mass on cart 1. A fitted ``amp_lag_s`` is not the plant's: the
    fit feeds the lag's period means to a plant without one (:func:`lagged_command`)."""
    plant = dict(values)
    plant["m1"] = values["m1"] + added_mass_kg
    if "amp_lag_s" in plant:
        plant["amp_lag_s"] = 0.0
    return base.with_overrides(
        {
            "plant": plant,
            "simulation": {
                "backlash_model": "deadzone",
                "friction_model": "coulomb",
                "noise_std_m": 0.0,
            },
        },
        "fit",
    )


def lagged_command(command: np.ndarray, lag_s: float, rate_hz: float) -> np.ndarray:
    """The mean over each period of a first-order lag's output (time constant ``lag_s``, from 0)
    driven by ``command`` held over each period: ``f(t) = u + (f0 - u) exp(-t/T)`` within a
    period, so the mean is ``u + (f0 - u) g`` with ``g = (T/dt)(1 - exp(-dt/T))``, and the next
    period starts from ``u + (f0 - u) exp(-dt/T)``. ``command`` itself when ``lag_s`` is 0."""
    if lag_s <= 0.0:
        return command
    dt = 1.0 / rate_hz
    e = math.exp(-dt / lag_s)
    g = (lag_s / dt) * -math.expm1(-dt / lag_s)
    u = np.asarray(command, dtype=float)
    start = np.asarray(sig.lfilter([0.0, 1.0 - e], [1.0, -e], u))  # output at each period's start
    return g * start + (1.0 - g) * u


def simulate_segment(
    cfg: RigConfig, log: ExperimentLog, seg: Segment, delay: int, lag_s: float = 0.0
) -> np.ndarray:
    """Positions (m) at samples ``start + 1 .. stop - 1`` of ``seg``, simulated from its state;
    ``lag_s``: the amplifier's lag the fit models (:func:`lagged_command`)."""
    q1, v1, q2, v2 = seg.x0
    x0 = (q1 - cfg.qdi, v1, 0.0, q2 - cfg.qdo, v2)
    plant = SimulatedPlant(cfg, x0=x0)
    command = lagged_command(log.command[: max(seg.stop - delay, 0)], lag_s, log.rate_hz)
    n = seg.stop - seg.start - 1
    out = np.empty((n, 2))
    step = plant.step
    for j in range(n):
        k = seg.start + j - delay
        step(float(command[k]) if k >= 0 else 0.0)
        s = plant.state
        out[j, 0], out[j, 1] = s[0], s[2]
    return out


def start_speed_basis(
    cfg: RigConfig, log: ExperimentLog, seg: Segment, count_m: float, lag_s: float = 0.0
) -> np.ndarray | None:
    """Orthonormal columns spanning how the residuals of a piece (in counts, as
    :class:`_Problem` orders them) move with its start velocities, or None for a piece that
    starts at rest (its velocities are known)."""
    if seg.from_rest:
        return None
    h = START_SPEED_STEP_M_S
    q1, v1, q2, v2 = seg.x0
    columns = []
    for dv1, dv2 in ((h, 0.0), (0.0, h)):
        up = replace(seg, x0=(q1, v1 + dv1, q2, v2 + dv2))
        down = replace(seg, x0=(q1, v1 - dv1, q2, v2 - dv2))
        sim_up = simulate_segment(cfg, log, up, log.delay_samples, lag_s)
        sim_down = simulate_segment(cfg, log, down, log.delay_samples, lag_s)
        columns.append(((sim_down - sim_up) / (2.0 * h * count_m)).ravel())  # of measured - sim
    u, sv, _ = np.linalg.svd(np.column_stack(columns), full_matrices=False)
    t = np.arange(1, seg.stop - seg.start) / log.rate_hz
    free_drift = math.sqrt(float(np.sum(t * t))) / count_m  # a free cart's column's norm
    keep = sv > 1e-3 * free_drift
    return u[:, keep] if keep.any() else None


# act through the backlash only (cart 2's parameters, the contact's)
CONTACT_PARAMS = frozenset({"m2", "sigma02", "fc2", "k", "c", "ab", "fs_ratio2", "fc_asym2"})
CONTACT_MARGIN_M = 1e-3  # a piece whose cart 1 came this close to an edge may touch cart 2


class _Problem:
    """The residual function over all pieces of all logs, in scaled parameters ``x`` (a value
    divided by :func:`scale_of`), and its Jacobian by forward differences.

    The Jacobian skips what cannot change: a piece in which cart 2 never moved and cart 1 stayed
    more than ``CONTACT_MARGIN_M`` inside the gap does not depend on the parameters that act
    through the backlash (``CONTACT_PARAMS``), so their columns are 0 there without simulating.

    Each piece's residuals are projected off its start-velocity directions
    (:func:`start_speed_basis`), computed by :meth:`fix_projection` at given parameters and held
    while the solver runs (a fixed linear map, so the Jacobian's differences see it too).
    """

    def __init__(
        self,
        logs: list[ExperimentLog],
        start: dict[str, float],
        stride: int = 1,
        progress: Callable[[str], None] | None = None,
        stage: str = "",
        params: tuple[str, ...] = PARAMS,
    ) -> None:
        self.logs = logs
        self.params = params
        self.unit = {p: scale_of(p, start) for p in params}  # what x is each value divided by
        self.evaluations = 0
        self.progress, self.stage = progress, stage
        self.count = 1.0 / logs[0].config.encoder.counts_per_m
        self.pieces = [(log, seg) for log in logs for seg in log.segments][::stride]
        self._x: np.ndarray | None = None
        self._parts: list[np.ndarray] = []
        self._contact: list[bool] = []
        self._bases: dict[tuple[int, int], np.ndarray | None] = {}

    def fix_projection(self, x: np.ndarray, logs: list[ExperimentLog] | None = None) -> None:
        """Compute the pieces' start-velocity directions at ``x`` (all pieces of ``logs``, or the
        problem's own)."""
        values = self.values(x)
        pieces, cfgs = self._pieces_and_configs(values, logs)
        lag = values.get("amp_lag_s", 0.0)
        for log, seg in pieces:
            basis = start_speed_basis(cfgs[id(log)], log, seg, self.count, lag)
            self._bases[(id(log), seg.start)] = basis

    def values(self, x: np.ndarray) -> dict[str, float]:
        return {p: float(xi) * self.unit[p] for p, xi in zip(self.params, x, strict=True)}

    def scaled(self, values: dict[str, float]) -> np.ndarray:
        return np.array([values[p] / self.unit[p] for p in self.params], dtype=float)

    def _configs(self, values: dict[str, float], logs: list[ExperimentLog]) -> dict[int, RigConfig]:
        return {id(log): plant_config(log.config, values, log.added_mass_kg) for log in logs}

    def _pieces_and_configs(
        self, values: dict[str, float], logs: list[ExperimentLog] | None
    ) -> tuple[list[tuple[ExperimentLog, Segment]], dict[int, RigConfig]]:
        """The pieces of ``logs`` (None: the problem's own) and each log's configuration."""
        if logs is None:
            return self.pieces, self._configs(values, self.logs)
        return [(lg, sg) for lg in logs for sg in lg.segments], self._configs(values, logs)

    def _piece(
        self, log: ExperimentLog, seg: Segment, values: dict[str, float], cfg: RigConfig
    ) -> tuple[np.ndarray, bool]:
        sim = simulate_segment(cfg, log, seg, log.delay_samples, values.get("amp_lag_s", 0.0))
        measured = log.q[seg.start + 1 : seg.stop]
        # the deflection's distance from either contact edge (d = q1 - q2 + ab + c/2, edges +-c/2)
        half = 0.5 * values["c"]
        d = sim[:, 0] - sim[:, 1] + values["ab"] + half
        contact = bool(
            np.ptp(sim[:, 1]) > 0.0
            or sim[0, 1] != seg.x0[2]
            or np.max(np.abs(d)) > half - CONTACT_MARGIN_M
        )
        r = ((measured - sim) / self.count).ravel()
        basis = self._bases[(id(log), seg.start)]
        if basis is not None:
            r = r - basis @ (basis.T @ r)
        return r, contact

    def residuals_by_segment(
        self, x: np.ndarray, logs: list[ExperimentLog] | None = None
    ) -> list[np.ndarray]:
        values = self.values(x)
        pieces, cfgs = self._pieces_and_configs(values, logs)
        out = [self._piece(log, seg, values, cfgs[id(log)]) for log, seg in pieces]
        self.evaluations += 1
        self._tell()
        if logs is None:
            self._x, self._parts, self._contact = x.copy(), [r for r, _ in out], [c for _, c in out]
        return [r for r, _ in out]

    def residuals(self, x: np.ndarray) -> np.ndarray:
        return np.concatenate(self.residuals_by_segment(x))

    def jacobian(self, x: np.ndarray, hi: np.ndarray) -> np.ndarray:
        if self._x is None or not np.array_equal(self._x, x):
            self.residuals(x)
        base = self._parts
        sizes = [r.size for r in base]
        J = np.zeros((sum(sizes), x.size))
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        for i, name in enumerate(self.params):
            h = DIFF_STEP * max(1.0, abs(float(x[i])))
            if x[i] + h > hi[i]:
                h = -h  # at the upper bound: a backward difference
            xi = x.copy()
            xi[i] += h
            values = self.values(xi)
            cfgs = self._configs(values, self.logs)
            for k, (log, seg) in enumerate(self.pieces):
                if name in CONTACT_PARAMS and not self._contact[k]:
                    continue
                r, _ = self._piece(log, seg, values, cfgs[id(log)])
                J[offsets[k] : offsets[k + 1], i] = (r - base[k]) / h
        self.evaluations += x.size
        self._tell()
        return J

    def _tell(self) -> None:
        if self.progress is not None:
            self.progress(f"{self.stage}: {self.evaluations} simulations of its pieces")


def _solve(
    problem: _Problem, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray, max_evaluations: int
) -> Any:
    """Robust least squares of ``problem`` from ``x0`` within the bounds."""
    return so.least_squares(
        problem.residuals,
        x0,
        jac=lambda x: problem.jacobian(x, hi),
        bounds=(lo, hi),
        loss="soft_l1",
        f_scale=LOSS_SCALE_COUNTS,
        x_scale="jac",
        max_nfev=max_evaluations,
        ftol=1e-6,
        xtol=1e-6,
    )


def bounds(
    logs: list[ExperimentLog], params: tuple[str, ...] = PARAMS
) -> tuple[np.ndarray, np.ndarray]:
    """Scaled bounds: each positive parameter within 1/20 to 20 times its start; ab (either sign:
    it depends on the pose the encoders were zeroed in) within the travel's span either way, so
    both contact edges (cart 1 - cart 2 = -ab and -ab - c) lie within reach of the travel; an
    extension's parameters within its limits."""
    safety = logs[0].config.safety
    span_mm = (safety.travel_max_m - safety.travel_min_m) / _AB_UNIT
    lo, hi = [], []
    for p in params:
        if p == "ab":
            low, high = -span_mm, span_mm
        elif p in PARAMS:
            low, high = 0.05, 20.0
        else:
            ext = extension_of(p)
            low, high = ext.limits[0] / ext.unit, ext.limits[1] / ext.unit
        lo.append(low)
        hi.append(high)
    return np.array(lo), np.array(hi)


def check_start_within_bounds(
    problem: _Problem, start: dict[str, float], lo: np.ndarray, hi: np.ndarray
) -> np.ndarray:
    """The scaled start, or :class:`IdentificationError` naming a start outside the bounds (never
    a clipped value: the closed forms found something the fit cannot represent)."""
    x0 = problem.scaled(start)
    for p, x, low, high in zip(problem.params, x0, lo, hi, strict=True):
        if not low < x < high:
            scale, unit = problem.unit[p], unit_label(p)
            raise IdentificationError(
                f"the closed-form start of {p} is {start[p]:.6g} {unit}, outside the fit's "
                f"range [{low * scale:.6g}, {high * scale:.6g}] {unit}"
                + (
                    ": the gap traverses place the contact edges beyond the travel; zero the "
                    "encoders again with both carts near the middle of the travel (docs: "
                    "commissioning, section 2) and repeat the experiments"
                    if p == "ab"
                    else ""
                )
            )
    return x0


def result_problems(
    values: dict[str, float],
    x: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    converged: bool,
    params: tuple[str, ...] = PARAMS,
) -> list[str]:
    """Why a fit's estimates must not be used: the solver did not converge, an estimate lies on
    a bound of the fit, or outside its physically plausible range (PLAUSIBLE)."""
    out = []
    if not converged:
        out.append(
            "the solver stopped at --max-evaluations before converging: rerun with a larger "
            "limit, or check the logs with --plot"
        )
    for p, xi, low, high in zip(params, x, lo, hi, strict=True):
        margin = BOUND_MARGIN * (high - low)
        unit = unit_label(p)
        if xi <= low + margin or xi >= high - margin:
            out.append(f"{p} = {values[p]:.6g} {unit} lies on a bound of the fit")
        elif p in PLAUSIBLE and not PLAUSIBLE[p][0] <= values[p] <= PLAUSIBLE[p][1]:
            a, b = PLAUSIBLE[p]
            out.append(
                f"{p} = {values[p]:.6g} {unit} is outside the plausible range [{a:g}, {b:g}] {unit}"
            )
    return out


def fit_logs(
    logs: list[ExperimentLog],
    start: dict[str, float],
    held_out: list[ExperimentLog] | None = None,
    max_evaluations: int = 60,
    progress: Callable[[str], None] | None = None,
    extensions: str | tuple[str, ...] = "auto",
) -> FitResult:
    """Fit the plant's parameters to ``logs`` from ``start``; predict ``held_out``.
    ``max_evaluations``: iterations of the solver at most; ``progress`` is told what the fit is
    doing as it goes (it decides how often to show it). ``extensions``: ``"auto"`` tries the
    EXTENSIONS when the plain model does not explain the logs and keeps those the evidence asks
    for (module docstring), ``"none"`` fits the plain model only, a tuple of names fits exactly
    that model."""
    t0 = time.perf_counter()
    if isinstance(extensions, tuple):
        unknown = [e for e in extensions if e not in EXTENSIONS]
        if unknown:
            raise IdentificationError(
                f"unknown model extension {', '.join(unknown)}: choose from {', '.join(EXTENSIONS)}"
            )
        if (why := missing_requirement(extensions)) is not None:
            raise IdentificationError(why)
    elif extensions not in ("auto", "none"):
        raise IdentificationError(f"extensions must be 'auto', 'none' or names, got {extensions!r}")
    check_identifiable(logs)
    for p in PARAMS:
        if p != "ab" and not start[p] > 0.0:
            raise IdentificationError(f"the start value of {p} must be > 0, got {start[p]!r}")
    held = held_out or []
    if isinstance(extensions, tuple):
        result = _fit_model(logs, start, held, extensions, None, max_evaluations, progress)
        result.wall_s = time.perf_counter() - t0
        return result
    plain = _fit_model(logs, start, held, (), None, max_evaluations, progress)
    explained = plain.diagnosis is None or not plain.diagnosis.mismatched
    if extensions == "none" or explained:
        plain.wall_s = time.perf_counter() - t0
        return plain
    choice = _choose_extensions(logs, start, held, plain, max_evaluations, progress)
    chosen = choice.extensions
    result = plain
    if chosen:
        result = _fit_model(logs, start, held, chosen, choice.values, max_evaluations, progress)
        result.evaluations += plain.evaluations
    result.evaluations += choice.evaluations
    result.candidates = choice.candidates
    if result.diagnosis is not None and result.diagnosis.mismatched:
        add_model_term(result, plain.values if chosen else choice.other)
    result.wall_s = time.perf_counter() - t0
    return result


@dataclass(frozen=True)
class Selection:
    """What the choice of extensions found (on a third of the pieces)."""

    extensions: tuple[str, ...]  # chosen
    candidates: list[Candidate]  # every model tried
    values: dict[str, float]  # the chosen model's estimates
    other: dict[str, float] | None  # the best extended model's when none was chosen
    evaluations: int  # simulations spent, in full-data units


def _choose_extensions(
    logs: list[ExperimentLog],
    start: dict[str, float],
    held: list[ExperimentLog],
    plain: FitResult,
    max_evaluations: int,
    progress: Callable[[str], None] | None,
) -> Selection:
    """Forward selection among EXTENSIONS on every COARSE_STRIDE-th piece (a third of the cost;
    every model judged on the same pieces), each model warm from the last one kept."""
    fits: list[FitResult] = []
    candidates: list[Candidate] = []

    def fit(model: tuple[str, ...], warm: dict[str, float]) -> FitResult | None:
        try:
            f = _fit_model(logs, start, held, model, warm, max_evaluations, progress, COARSE_STRIDE)
        except IdentificationError:  # e.g. a parameter it cannot estimate: not this model
            candidates.append(Candidate(model, math.nan, False))
            return None
        fits.append(f)
        candidates.append(Candidate(model, f.prediction_error, not f.problems))
        return f if not f.problems else None

    def spent() -> int:
        return round(sum(f.evaluations for f in fits) / COARSE_STRIDE)  # in full-data units

    current = fit((), plain.values)
    if current is None:  # the plain model on a third of the pieces: nothing to compare with
        return Selection((), candidates, plain.values, None, spent())
    remaining = list(EXTENSIONS)
    other = None  # the best extended model when none is kept
    while remaining:
        models = [(*current.extensions, n) for n in remaining]
        ready = [m for m in models if missing_requirement(m) is None]
        tried = [f for model in ready if (f := fit(model, current.values))]
        best = min(tried, key=lambda f: f.prediction_error, default=None)
        if (
            best is None
            or best.prediction_error > (1.0 - SELECTION_GAIN) * current.prediction_error
        ):
            if best is not None and not current.extensions:
                other = best.values
            break
        current = best
        remaining.remove(best.extensions[-1])
    chosen = current.extensions
    marked = [replace(c, chosen=c.extensions == chosen) for c in candidates]
    return Selection(chosen, marked, current.values, other, spent())


def _fit_model(
    logs: list[ExperimentLog],
    start: dict[str, float],
    held_out: list[ExperimentLog],
    extensions: tuple[str, ...],
    warm: dict[str, float] | None,
    max_evaluations: int,
    progress: Callable[[str], None] | None,
    stride: int = 1,
) -> FitResult:
    """One model's fit: from the closed-form ``start`` in two stages, or (``warm``: an earlier
    fit's estimates, the extensions' own starts added) at once on every ``stride``-th piece
    (stride > 1: no diagnosis, which needs every piece)."""
    params = model_params(extensions)
    plant = logs[0].config.plant
    ext_start = {
        p: v
        for name in extensions
        for p, v in zip(EXTENSIONS[name].params, EXTENSIONS[name].starts(plant), strict=True)
    }
    start = {**ext_start, **start}
    label = "plain model" if not extensions else "with " + " + ".join(extensions)
    which = "all pieces" if stride == 1 else f"one piece in {stride}"
    problem = _Problem(logs, start, stride, progress, f"{label}: {which}", params)
    lo, hi = bounds(logs, params)
    if warm is None:
        x0 = check_start_within_bounds(problem, start, lo, hi)
        # first on every COARSE_STRIDE-th piece (a third of the simulation per evaluation), then
        # on all of them from there: the long way from the closed-form starts is walked cheaply
        coarse = _Problem(
            logs, start, COARSE_STRIDE, progress, f"{label}: one piece in {COARSE_STRIDE}", params
        )
        coarse.fix_projection(x0)
        x1 = _solve(coarse, x0, lo, hi, max_evaluations).x
        problem.evaluations += round(coarse.evaluations / COARSE_STRIDE)  # in full-data units
    else:
        x1 = np.clip(problem.scaled({**start, **warm}), lo, hi)
    problem.fix_projection(x1)
    sol = _solve(problem, x1, lo, hi, max_evaluations)
    values = problem.values(sol.x)
    converged = bool(sol.status > 0)
    parts = problem.residuals_by_segment(sol.x)
    ci95, effective, corr, influence = _intervals(sol.jac, parts, problem)
    unknown = [p for p in params if not math.isfinite(ci95[p])]
    if unknown:
        raise IdentificationError(
            f"the uncertainty of {', '.join(unknown)} cannot be estimated: a single piece of the "
            "logs determines it (without it the rest do not); run the experiments that "
            "identify it again and fit all the logs together"
        )
    labels = [
        f"{log.experiment} in {log.path.name}, {seg.start / log.rate_hz:.1f}-"
        f"{seg.stop / log.rate_hz:.1f} s"
        for log in logs
        for seg in log.segments
    ]
    held_parts = []
    for log in held_out:
        problem.fix_projection(sol.x, [log])
        held_parts.append((log, problem.residuals_by_segment(sol.x, [log])))
    # the residual RMS of each log, with its floor
    diagnosis = diagnose(logs, parts, held_parts) if stride == 1 else None
    rms = {d.log: d.rms_counts for d in diagnosis.logs if not d.held_out} if diagnosis else {}
    held = {d.log: d.rms_counts for d in diagnosis.logs if d.held_out} if diagnosis else {}
    held_loss = sum(soft_l1_loss(r) for _, rs in held_parts for r in rs)
    return FitResult(
        values=values,
        ci95=ci95,
        effective_pieces=effective,
        correlation=corr,
        start=dict(start),
        residual_rms_counts=rms,
        held_out_rms_counts=held,
        delay_samples={str(log.path): log.delay_samples for log in [*logs, *held_out]},
        cost=float(sol.cost),
        converged=converged,
        problems=result_problems(values, sol.x, lo, hi, converged, params),
        diagnosis=diagnosis,
        evaluations=problem.evaluations,
        segments=len(parts),
        extensions=extensions,
        prediction_error=leave_one_piece_out_loss(sol.jac, parts, influence) + held_loss,
        interval_warnings=wide_interval_warnings(values, ci95, influence, params, labels),
    )


def wide_interval_warnings(
    values: dict[str, float],
    ci95: dict[str, float],
    influence: np.ndarray,
    params: tuple[str, ...],
    pieces: list[str],
) -> list[str]:
    """Why the intervals of some plain parameters say nothing of the uncertainty: a 95 %
    half-width wider than the (positive) estimate itself. That is the jackknife resting on one
    piece whose removal the others cannot absorb (``influence``: each piece's, in the order of
    ``params``; ``pieces``: what each piece is), not a measure of how well the value is known."""
    wide = [p for p in PARAMS if p != "ab" and ci95[p] > abs(values[p])]
    if not wide:
        return []
    column = params.index(wide[0])
    heaviest = pieces[int(np.argmax(np.abs(influence[:, column])))]
    experiment = heaviest.split(" ", 1)[0]
    shown = ", ".join(f"{p} = {values[p]:.4g} +- {ci95[p]:.3g} {unit_label(p)}" for p in wide)
    return [
        f"the 95 % intervals of {', '.join(wide)} are wider than the estimates ({shown}): "
        f"they rest on one piece ({heaviest}), which the other pieces cannot stand in for, and "
        "say nothing of how well the values are known; repeat `ecp-rt identify run "
        f"{experiment}` (with the same added mass) and fit all the logs together"
    ]


def add_model_term(result: FitResult, other: dict[str, float] | None) -> None:
    """Widen the intervals of a model that does not explain the logs by its model term: each
    plain parameter's change between ``result`` and the ``other`` model's estimates (the plain
    model when an extension was chosen, else the best extension tried), added in quadrature to
    the jackknife's half-width. The jackknife sees the noise and how the pieces disagree, not the
    bias that a missing piece of physics puts into all of them alike; how far the estimates move
    when the model changes is the measure of that bias the fit has."""
    if other is None:
        return
    for p in PARAMS:
        term = abs(result.values[p] - other[p])
        result.model_term[p] = term
        result.ci95[p] = math.hypot(result.ci95[p], term)


def soft_l1_loss(r: np.ndarray) -> float:
    """The fit's loss of residuals ``r`` (counts): ``sum 2 s^2 (sqrt(1 + (r/s)^2) - 1)``, ``s`` =
    LOSS_SCALE_COUNTS (the cost ``least_squares`` minimizes, times 2)."""
    z = (np.asarray(r) / LOSS_SCALE_COUNTS) ** 2
    return float(2.0 * LOSS_SCALE_COUNTS**2 * np.sum(np.sqrt(1.0 + z) - 1.0))


def leave_one_piece_out_loss(
    jac: np.ndarray, parts: list[np.ndarray], influence: np.ndarray
) -> float:
    """The loss of each piece predicted by the estimates without it (the jackknife's one
    Gauss-Newton step, :func:`_intervals`), summed over the pieces: a cross-validated measure of
    how well the model predicts, which an extra parameter lowers only if the pieces agree on it.
    ``jac`` is scaled for the soft-L1 loss; each row is unscaled by ``(1 + z)^(3/4)``."""
    J = np.asarray(jac)
    total, row = 0.0, 0
    for r, delta in zip(parts, influence, strict=True):
        Jg = J[row : row + r.size]
        row += r.size
        z = (r / LOSS_SCALE_COUNTS) ** 2
        total += soft_l1_loss(r + (Jg @ delta) * (1.0 + z) ** 0.75)
    return total


def robust_residuals(r: np.ndarray) -> np.ndarray:
    """Residuals (counts) scaled as ``least_squares`` scales them for the soft-L1 loss, so that
    with its scaled Jacobian ``J`` the score ``J.T @ robust_residuals(r)`` is the loss's
    gradient: ``r rho'(z) / sqrt(rho'(z) + 2 z rho''(z))`` with ``z = (r / LOSS_SCALE_COUNTS)^2``,
    which for soft-L1 is ``r (1 + z)^(1/4)``."""
    z = (r / LOSS_SCALE_COUNTS) ** 2
    return r * (1.0 + z) ** 0.25


def _intervals(
    jac: np.ndarray, parts: list[np.ndarray], problem: _Problem
) -> tuple[dict[str, float], dict[str, float], np.ndarray, np.ndarray]:
    """95 % half-widths, the effective numbers of pieces, the correlation matrix and each piece's
    influence (how far the scaled estimates move without it) from the cluster jackknife over the
    pieces (module docstring). The parameters that a single piece determines (without it the
    rest do not) get NaN intervals: the caller refuses them."""
    J = np.asarray(jac)  # least_squares' Jacobian, scaled for the soft-L1 loss
    A = J.T @ J
    G = len(parts)
    parts = [robust_residuals(r) for r in parts]  # the residuals on the same scale
    influence = np.zeros((G, A.shape[0]))
    alone = np.zeros(A.shape[0], dtype=bool)  # parameters that a single piece determines
    row = 0
    for k, r in enumerate(parts):
        Jg = J[row : row + r.size]
        row += r.size
        Ag = Jg.T @ Jg
        try:
            # the piece's leverage: 1 along a direction of the parameters that only it determines
            leverage, directions = np.linalg.eig(np.linalg.solve(A, Ag))
        except np.linalg.LinAlgError:  # A singular: no piece determines anything for sure
            alone[:] = True
            break
        top = int(np.argmax(leverage.real))
        if leverage.real[top] >= 1.0 - LEVERAGE_MARGIN:
            weight = np.abs(directions[:, top].real)
            alone |= weight > 0.1 * weight.max()
        else:
            influence[k] = np.linalg.solve(A - Ag, Jg.T @ r)
    cov = influence.T @ influence * ((G - 1) / max(G, 1))
    std_x = np.where(alone, math.nan, np.sqrt(np.maximum(np.diag(cov), 0.0)))
    squares = influence * influence
    with np.errstate(invalid="ignore", divide="ignore"):
        effective = squares.sum(axis=0) ** 2 / (squares * squares).sum(axis=0)
    effective = np.clip(np.nan_to_num(effective, nan=1.0), 1.0, G)
    t = st.t.ppf(0.975, np.maximum(effective - 1.0, 1.0))
    params = problem.params
    scale = np.array([problem.unit[p] for p in params])
    ci = {p: float(ti * s * u) for p, ti, s, u in zip(params, t, std_x, scale, strict=True)}
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std_x, std_x)
    pieces = {p: float(g) for p, g in zip(params, effective, strict=True)}
    return ci, pieces, np.nan_to_num(corr), influence
