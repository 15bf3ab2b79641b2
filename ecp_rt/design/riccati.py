"""Algebraic Riccati equations with indefinite quadratic terms, solved via the Hamiltonian.

``A' X + X A - X R X + Q = 0`` with symmetric ``R`` (possibly indefinite, as in H-infinity) and
``Q``. The stabilizing solution comes from the ordered real Schur form of the Hamiltonian ``H = [[A,
-R], [-Q, -A']]``: the basis ``[U1; U2]`` of its stable invariant subspace gives ``X = U2 U1^-1``.
Every result is verified (residual, symmetry, closed-loop stability) and every failure says which
condition broke.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla


class RiccatiError(ValueError):
    """The Riccati equation has no stabilizing solution, or the computed one failed verification."""

    def __init__(self, message: str, reason: str) -> None:
        super().__init__(message)
        # machine-readable: "imaginary_axis", "singular_basis", "residual", ...
        self.reason = reason


@dataclass(frozen=True)
class RiccatiSolution:
    """A verified stabilizing solution ``X`` with its checks."""

    X: np.ndarray
    residual: float  # ||A'X + XA - XRX + Q||_F / max(1, ||Q||_F + ||A'X||_F + ||XRX||_F), relative
    closed_loop_max_real: float  # max Re eig(A - R X), < 0 for a stabilizing solution
    min_eig: float  # smallest eigenvalue of X


def _residual(A: np.ndarray, R: np.ndarray, Q: np.ndarray, X: np.ndarray) -> float:
    ax = A.T @ X
    xrx = X @ R @ X
    res = ax + ax.T - xrx + Q
    scale = max(1.0, float(np.linalg.norm(Q) + 2 * np.linalg.norm(ax) + np.linalg.norm(xrx)))
    return float(np.linalg.norm(res) / scale)


def solve_stabilizing_care(
    A: np.ndarray, R: np.ndarray, Q: np.ndarray, *, name: str = "Riccati", tol: float = 1e-8
) -> RiccatiSolution:
    """Stabilizing solution of ``A'X + XA - XRX + Q = 0`` (R, Q symmetric), verified.

    Raises :class:`RiccatiError` when the Hamiltonian has eigenvalues on (or numerically near) the
    imaginary axis, when the stable subspace is not a graph (singular ``U1``), or when the result
    fails the residual, symmetry or stability check.
    """
    n = A.shape[0]
    H = np.block([[A, -R], [-Q, -A.T]])
    eigs = np.linalg.eigvals(H)
    scale = max(1.0, float(np.max(np.abs(eigs))))
    margin = float(np.min(np.abs(eigs.real)))
    if margin <= 1e-10 * scale:
        raise RiccatiError(
            f"{name}: the Hamiltonian has an eigenvalue on the imaginary axis (|Re| = "
            f"{margin:.3g}); "
            "no stabilizing solution exists (an uncontrollable/unobservable mode on the axis, or "
            "gamma too small)",
            "imaginary_axis",
        )
    _T, Z, sdim = sla.schur(H, output="real", sort="lhp")
    if sdim != n:
        raise RiccatiError(
            f"{name}: the Hamiltonian has {sdim} stable eigenvalues, expected {n}", "dichotomy"
        )
    U1, U2 = Z[:n, :n], Z[n:, :n]
    cond = np.linalg.cond(U1)
    if not np.isfinite(cond) or cond > 1e12:
        raise RiccatiError(
            f"{name}: the stable invariant subspace is not a graph (cond(U1) = {cond:.3g}); "
            "the stabilizing solution does not exist or is unbounded (gamma at or below its "
            "infimum)",
            "singular_basis",
        )
    X = np.linalg.solve(U1.T, U2.T).T
    asym = float(np.linalg.norm(X - X.T)) / max(1.0, float(np.linalg.norm(X)))
    if asym > 1e-6:
        raise RiccatiError(
            f"{name}: computed solution is not symmetric (relative asymmetry {asym:.3g})",
            "asymmetric",
        )
    X = 0.5 * (X + X.T)
    res = _residual(A, R, Q, X)
    if res > tol:
        raise RiccatiError(
            f"{name}: residual {res:.3g} exceeds {tol:.1g}; the problem is ill-conditioned",
            "residual",
        )
    cl = float(np.max(np.linalg.eigvals(A - R @ X).real))
    if cl >= 0.0:
        raise RiccatiError(
            f"{name}: solution is not stabilizing (max Re eig(A - R X) = {cl:.3g})",
            "not_stabilizing",
        )
    return RiccatiSolution(
        X=X, residual=res, closed_loop_max_real=cl, min_eig=float(np.min(np.linalg.eigvalsh(X)))
    )
