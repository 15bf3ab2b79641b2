"""H-infinity design of the paper (eq 16-24): design model, assumptions A1-A4, Riccati solutions,
gamma_min.

Pure functions, no I/O. The design model is the linearization of f1 (eq 38) at the origin with an
explicit coupling stiffness and physically scaled weights (docs/design.md section 3):

* disturbances ``w = [w01/n0, w02/n0, w11/d0, w12/d0]`` normalized by the expected noise level
  ``n0`` (m) and force-disturbance level ``d0`` (N), so that ``B1 = g1(0) diag(n0, n0, d0, d0)``;
* measurements normalized by ``n0``: ``C2 = [e1'; e4'] / n0`` and ``D21 = [I 0]`` (A4 holds
  exactly);
* penalty ``z = [u; rho x4]`` in newtons: ``C1 = [0; rho e4']``, ``D12 = [1; 0]`` (A3 holds
  exactly).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ecp_rt.config import ControllerSection, DesignSection, PlantParams, RigConfig
from ecp_rt.design.model import smooth_eta_scale, smooth_force_slope
from ecp_rt.design.riccati import RiccatiError, RiccatiSolution, solve_stabilizing_care
from ecp_rt.errors import DesignError

RESIDUAL_TOL = 1e-8


@dataclass(frozen=True)
class DesignModel:
    """The normalized linear design model (eq 21) and the scalings behind it."""

    A: np.ndarray
    B1: np.ndarray
    B2: np.ndarray
    C1: np.ndarray
    C2: np.ndarray
    D12: np.ndarray
    D21: np.ndarray
    coupling_stiffness: float  # N/m, the stiffness that replaces dT/dd at d = 0
    coupling_choice: str
    noise_level_m: float
    disturbance_level_n: float
    rho: float


@dataclass(frozen=True)
class HinfDesign:
    """Result of a design: gamma, the verified Riccati solutions and the gains."""

    model: DesignModel
    gamma: float
    gamma_min: float
    epsilon: float
    P: np.ndarray
    Z: np.ndarray
    residual_P: float
    residual_Z: float
    # gamma_min of the textbook problem (epsilon = 0), for cross-checks
    gamma_min_unperturbed: float
    checks: dict[str, bool] = field(default_factory=dict)

    @property
    def K(self) -> np.ndarray:
        """State-feedback gain of the attenuator, ``u = -K xi`` with ``K = B2' P`` (eq 25), 1 x 5 in
        N per state unit."""
        K: np.ndarray = self.model.B2.T @ self.P
        return K

    @property
    def L(self) -> np.ndarray:
        """Filter gain on the raw measurement error in metres: ``Z C2' / n0`` (5 x 2, eq 26
        de-normalized)."""
        L: np.ndarray = self.Z @ self.model.C2.T / self.model.noise_level_m
        return L

    def to_dict(self) -> dict:
        """JSON-ready dictionary of the design (matrices as nested lists)."""
        m = self.model
        mats = {
            name: getattr(m, name).tolist() for name in ("A", "B1", "B2", "C1", "C2", "D12", "D21")
        }
        return {
            "gamma": self.gamma,
            "gamma_min": self.gamma_min,
            "gamma_min_unperturbed": self.gamma_min_unperturbed,
            "feasible": True,
            "epsilon": self.epsilon,
            "coupling": {"choice": m.coupling_choice, "stiffness_n_per_m": m.coupling_stiffness},
            "weights": {
                "rho_n_per_m": m.rho,
                "noise_level_m": m.noise_level_m,
                "disturbance_level_n": m.disturbance_level_n,
            },
            "matrices": mats,
            "P": self.P.tolist(),
            "Z": self.Z.tolist(),
            "K": self.K.tolist(),
            "L": self.L.tolist(),
            "residual_P": self.residual_P,
            "residual_Z": self.residual_Z,
            "checks": dict(self.checks),
        }


def coupling_stiffness(
    plant: PlantParams, choice: str | float, smooth_shape: str
) -> tuple[float, str]:
    """The coupling stiffness of the design model for a config choice, with a name for reports."""
    if not isinstance(choice, str):
        return float(choice), f"{float(choice):g} N/m (given)"
    h = smooth_eta_scale(plant.c, smooth_shape)
    if choice == "engaged":
        return plant.k, "engaged spring k"
    if choice == "contact":
        return smooth_force_slope(
            0.5 * plant.c, plant.k, h
        ), f"slope of the {smooth_shape} smooth model at d = c/2"
    if choice == "tangent":
        slope = smooth_force_slope(0.0, plant.k, h)
        raise DesignError(
            "design.coupling = 'tangent': the tangent of the smooth backlash at the centre of the "
            "gap is "
            f"dT/dd = k(1 - sech^2(0)) = {slope:g} N/m, which cuts cart 2 off from the motor in "
            "the linear design "
            "model: (A, B2) is not stabilizable and eq 23 has no stabilizing solution for any "
            "gamma. "
            "Use coupling = 'engaged' (the contact spring k), 'contact' (the slope at d = c/2) or "
            "a stiffness in N/m."
        )
    raise DesignError(f"unknown design.coupling {choice!r}")


def design_model(
    plant: PlantParams, design: DesignSection, controller: ControllerSection
) -> DesignModel:
    """Linearization of f1 (eq 38) at x = 0 with the configured coupling stiffness and weights (eq
    22)."""
    kc, kc_name = coupling_stiffness(plant, design.coupling, design.smooth_backlash)
    m1, m2 = plant.m1, plant.m2
    l1, l2, l3 = controller.lambda1, controller.lambda2, controller.lambda3
    n0, d0, rho = design.noise_level_m, design.disturbance_level_n, design.rho
    A = np.array(
        [
            [0.0, 1.0, 0.0, 0.0, 0.0],
            [-kc / m1, -plant.sigma01 / m1, -l1 / m1, (kc - l2) / m1, -l3 / m1],
            [0.0, 0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 1.0],
            [kc / m2, 0.0, 0.0, -kc / m2, -plant.sigma02 / m2],
        ]
    )
    B1 = np.zeros((5, 4))
    B1[1, 2] = d0 / m1
    B1[4, 3] = d0 / m2
    B2 = np.array([[0.0], [1.0 / m1], [0.0], [0.0], [0.0]])
    C1 = np.zeros((2, 5))
    C1[1, 3] = rho
    D12 = np.array([[1.0], [0.0]])
    C2 = np.zeros((2, 5))
    C2[0, 0] = C2[1, 3] = 1.0 / n0
    D21 = np.hstack([np.eye(2), np.zeros((2, 2))])
    return DesignModel(A, B1, B2, C1, C2, D12, D21, kc, kc_name, n0, d0, rho)


def _uncontrollable_modes(A: np.ndarray, B: np.ndarray, tol: float = 1e-9) -> list[complex]:
    """Eigenvalues ``s`` of A where ``[A - sI, B]`` loses rank (PBH test): the uncontrollable
    modes."""
    n = A.shape[0]
    bad = []
    for s in np.linalg.eigvals(A):
        sv = np.linalg.svd(np.hstack([A - s * np.eye(n), B]), compute_uv=False)
        if sv[-1] <= tol * max(1.0, sv[0]):
            bad.append(complex(s))
    return bad


def check_assumptions(m: DesignModel) -> dict[str, bool]:
    """Check A1-A4 (stabilizability/detectability by PBH, orthogonality and normalization); raise if
    one fails."""
    problems = []
    checks: dict[str, bool] = {}
    pairs = {
        "A1 (A, B1) stabilizable": (m.A, m.B1),
        "A1 (C1, A) detectable": (m.A.T, m.C1.T),
        "A2 (A, B2) stabilizable": (m.A, m.B2),
        "A2 (C2, A) detectable": (m.A.T, m.C2.T),
    }
    for label, (a, b) in pairs.items():
        unstable = [s for s in _uncontrollable_modes(a, b) if s.real >= -1e-9]
        checks[label] = not unstable
        if unstable:
            modes = ", ".join(f"{s.real:.3g}{s.imag:+.3g}j" for s in unstable)
            problems.append(f"{label} fails: mode(s) {modes} cannot be reached")
    a3 = bool(
        np.allclose(m.D12.T @ m.C1, 0) and np.allclose(m.D12.T @ m.D12, np.eye(m.D12.shape[1]))
    )
    a4 = bool(
        np.allclose(m.B1 @ m.D21.T, 0) and np.allclose(m.D21 @ m.D21.T, np.eye(m.D21.shape[0]))
    )
    checks["A3 D12'C1 = 0, D12'D12 = I"] = a3
    checks["A4 B1 D21' = 0, D21 D21' = I"] = a4
    if not a3:
        problems.append("A3 fails: D12'C1 != 0 or D12'D12 != I")
    if not a4:
        problems.append("A4 fails: B1 D21' != 0 or D21 D21' != I")
    if problems:
        raise DesignError(
            "design model violates the paper's assumptions: "
            + "; ".join(problems)
            + ". Check the coupling stiffness (design.coupling) and the weights."
        )
    return checks


def solve_riccatis(
    m: DesignModel, gamma: float, epsilon: float
) -> tuple[RiccatiSolution, RiccatiSolution]:
    """Solve eq 23 for P and eq 24 for Z at ``gamma``; raise RiccatiError (with a reason) if
    infeasible."""
    n = m.A.shape[0]
    eye = np.eye(n)
    g2 = gamma * gamma
    R_p = m.B2 @ m.B2.T - (m.B1 @ m.B1.T) / g2
    Q_p = m.C1.T @ m.C1 + epsilon * eye
    sol_p = solve_stabilizing_care(m.A, R_p, Q_p, name="eq 23 (P)", tol=RESIDUAL_TOL)
    P = sol_p.X
    if sol_p.min_eig <= 0.0:
        raise RiccatiError(
            f"eq 23: P is not positive definite (min eig {sol_p.min_eig:.3g})", "not_definite"
        )
    A_eps = m.A + (m.B1 @ m.B1.T) @ P / g2
    R_z = m.C2.T @ m.C2 - (P @ m.B2 @ m.B2.T @ P) / g2
    Q_z = m.B1 @ m.B1.T + epsilon * eye
    # eq 24 is the dual: A_eps Z + Z A_eps' - Z R_z Z + Q_z = 0
    sol_z = solve_stabilizing_care(A_eps.T, R_z, Q_z, name="eq 24 (Z)", tol=RESIDUAL_TOL)
    if sol_z.min_eig <= 0.0:
        raise RiccatiError(
            f"eq 24: Z is not positive definite (min eig {sol_z.min_eig:.3g})", "not_definite"
        )
    return sol_p, sol_z


def is_feasible(m: DesignModel, gamma: float, epsilon: float) -> bool:
    """True when both perturbed Riccati equations have verified positive-definite stabilizing
    solutions."""
    try:
        solve_riccatis(m, gamma, epsilon)
    except RiccatiError:
        return False
    return True


def gamma_min(m: DesignModel, epsilon: float, rel_tol: float = 1e-4) -> float:
    """Smallest feasible gamma by bisection (to ``rel_tol``), returned as the feasible upper end."""
    hi = 1.0
    while not is_feasible(m, hi, epsilon):
        hi *= 2.0
        if hi > 1e8:
            raise DesignError(
                "no feasible gamma up to 1e8: the design model is degenerate; check "
                "design.coupling and the weights"
            )
    lo = hi / 2.0
    while lo > 1e-8 and is_feasible(m, lo, epsilon):
        hi, lo = lo, lo / 2.0
    while (hi - lo) > rel_tol * hi:
        mid = 0.5 * (lo + hi)
        if is_feasible(m, mid, epsilon):
            hi = mid
        else:
            lo = mid
    return hi


def design_from_config(
    cfg: RigConfig, *, gamma: float | None = None, gamma_factor: float | None = None
) -> HinfDesign:
    """Full design from a config: model, assumptions, gamma_min, the chosen gamma and its Riccati
    solutions.

    ``gamma`` (absolute) overrides ``gamma_factor``; both default to the config's design section
    (``design.gamma`` if present, else ``design.gamma_factor`` times gamma_min).
    """
    d = cfg.design
    m = design_model(cfg.plant, d, cfg.controller)
    checks = check_assumptions(m)
    eps = d.epsilon
    gmin = gamma_min(m, eps, d.bisection_rel_tol)
    if gamma is None and gamma_factor is None:
        gamma = d.gamma
        gamma_factor = d.gamma_factor
    if gamma is None:
        assert gamma_factor is not None
        if not gamma_factor > 1.0:
            raise DesignError(
                f"gamma factor {gamma_factor:g} must be > 1 (a multiple of gamma_min = {gmin:.6g})"
            )
        gamma = gamma_factor * gmin
    if not math.isfinite(gamma) or gamma <= 0:
        raise DesignError(f"gamma = {gamma!r} must be a positive number")
    try:
        sol_p, sol_z = solve_riccatis(m, gamma, eps)
    except RiccatiError as exc:
        raise InfeasibleGamma(gamma, gmin, str(exc)) from None
    gmin0 = gamma_min(m, 0.0, d.bisection_rel_tol) if eps > 0 else gmin
    return HinfDesign(
        m, gamma, gmin, eps, sol_p.X, sol_z.X, sol_p.residual, sol_z.residual, gmin0, checks
    )


class InfeasibleGamma(DesignError):
    """The requested gamma is below gamma_min (the Riccati equations have no admissible
    solution)."""

    def __init__(self, gamma: float, gmin: float, why: str, *, how: str | None = None) -> None:
        """``how``: how to ask for a larger gamma where the error is shown (default: the
        configuration keys, which every command reads)."""
        self.gamma = gamma
        self.gamma_min = gmin
        self.why = why
        how = how or (
            f"design.gamma > {gmin:.6g}, or design.gamma_factor (e.g. 1.5) without design.gamma, "
            "in the --config file"
        )
        super().__init__(
            f"gamma = {gamma:.6g} is infeasible: gamma_min = {gmin:.6g} for this design model "
            f"({why}). Choose a larger gamma: {how}; or relax the weights (design.rho, "
            "design.noise_level_m, design.disturbance_level_n)."
        )
