"""The fit's treatment of its pieces: the elimination of their start velocities (a piece started
from a wrong velocity estimate leaves almost nothing after the projection, a wrong parameter still
shows) and the intervals, the jackknife over the pieces."""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
import scipy.optimize as so
import scipy.stats as stats

from ecp_rt.config import load_config
from ecp_rt.ident.fit import (
    LOSS_SCALE_COUNTS,
    PARAMS,
    _intervals,
    _Problem,
    bounds,
    check_start_within_bounds,
    plant_config,
    result_problems,
    robust_residuals,
    simulate_segment,
    start_speed_basis,
    wide_interval_warnings,
)
from ecp_rt.ident.logs import ExperimentLog, IdentificationError, Segment

SAMPLES = 250  # one piece (CHUNK_S at 1 kHz)


def _log_of(cfg, command: np.ndarray, x0: tuple[float, float, float, float]) -> ExperimentLog:
    """A log whose one piece is the true plant's response to ``command`` from ``x0``."""
    n = len(command)
    true_piece = Segment(0, n, x0)
    draft = ExperimentLog(
        path=Path("synthetic.mcap"),
        sha256="0" * 64,
        experiment="chirp",
        identifies=("m1",),
        added_mass_kg=0.0,
        config=cfg,
        backend="sim",
        q=np.zeros((n, 2)),
        command=command,
        move=np.zeros(n),
        move_kinds=("Chirp",),
        segments=(true_piece,),
    )
    q = np.empty((n, 2))
    q[0] = (x0[0], x0[2])
    q[1:] = simulate_segment(cfg, draft, true_piece, 0)
    draft.q = q
    return draft


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(r * r)))


def test_a_wrong_start_velocity_is_projected_out_and_a_wrong_mass_is_not():
    base = load_config()
    values = {p: float(getattr(base.plant, p)) for p in PARAMS}
    cfg = plant_config(base, values, 0.0)
    t = np.arange(SAMPLES) / cfg.rate_hz
    command = 1.5 * np.sin(2.0 * np.pi * 8.0 * t)  # cart 1 oscillates well inside the gap
    x0 = (cfg.qdi, 0.01, cfg.qdo, 0.0)  # cart 1 moving, cart 2 at rest
    log = _log_of(cfg, command, x0)
    assert np.ptp(log.q[:, 1]) == 0.0  # cart 1 stays clear of cart 2
    count = 1.0 / cfg.encoder.counts_per_m
    measured = log.q[1:]

    wrong = Segment(0, SAMPLES, (x0[0], x0[1] + 3e-4, x0[2], x0[3]))  # the smoother's error
    basis = start_speed_basis(cfg, log, wrong, count)
    assert basis is not None and basis.shape[0] == 2 * (SAMPLES - 1)
    assert np.allclose(basis.T @ basis, np.eye(basis.shape[1]))
    raw = ((measured - simulate_segment(cfg, log, wrong, 0)) / count).ravel()
    projected = raw - basis @ (basis.T @ raw)
    assert _rms(raw) > 2.0  # counts: the wrong start speed alone would dominate the fit
    assert _rms(projected) < 0.02 * _rms(raw)

    heavier = plant_config(base, {**values, "m1": 1.03 * values["m1"]}, 0.0)
    right_start = Segment(0, SAMPLES, x0)
    off = ((measured - simulate_segment(heavier, log, right_start, 0)) / count).ravel()
    kept = off - basis @ (basis.T @ off)
    # over a piece, part of a mass error looks like a start velocity (the forced response's drift);
    # its oscillation does not, and stays for the fit
    assert _rms(kept) > 0.2 * _rms(off) > 0.0


def test_a_piece_from_rest_keeps_all_its_residuals():
    base = load_config()
    cfg = plant_config(base, {p: float(getattr(base.plant, p)) for p in PARAMS}, 0.0)
    x0 = (cfg.qdi, 0.0, cfg.qdo, 0.0)
    log = _log_of(cfg, np.full(SAMPLES, 0.5), x0)
    rest = Segment(0, SAMPLES, x0, from_rest=True)
    assert start_speed_basis(cfg, log, rest, 1.0 / cfg.encoder.counts_per_m) is None


class _Scales:
    """What the interval code needs of a problem: the parameters and their scales."""

    params = PARAMS
    unit: ClassVar[dict[str, float]] = {p: 1e-3 if p == "ab" else 1.0 for p in PARAMS}


def test_the_intervals_are_the_jackknife_over_the_pieces():
    """For a linear problem one Gauss-Newton step is the exact leave-one-piece-out estimate, so the
    intervals must equal those of the explicit refits without each piece, with the t quantile of
    the effective number of pieces."""
    rng = np.random.default_rng(3)
    sizes = rng.integers(20, 60, size=15)
    J = rng.normal(size=(int(sizes.sum()), len(PARAMS)))
    J[: sizes[0], 0] *= 30.0  # the first piece carries much of parameter 0: a high leverage
    # residuals far inside the soft-L1 loss's linear range: the loss changes nothing there
    y = J @ rng.normal(size=len(PARAMS)) + 1e-3 * rng.normal(size=J.shape[0])
    theta = np.linalg.lstsq(J, y, rcond=None)[0]
    r = y - J @ theta
    edges = np.concatenate([[0], np.cumsum(sizes)])
    parts = [r[a:b] for a, b in itertools.pairwise(edges)]
    left_out = []
    for a, b in itertools.pairwise(edges):
        keep = np.r_[0:a, b : J.shape[0]]
        left_out.append(np.linalg.lstsq(J[keep], y[keep], rcond=None)[0])
    G = len(sizes)
    spread = np.sqrt((G - 1) / G * np.sum((np.array(left_out) - theta) ** 2, axis=0))
    ci, effective, corr, _ = _intervals(J, parts, _Scales())  # type: ignore[arg-type]
    influence_squared = (np.array(left_out) - theta) ** 2
    kish = influence_squared.sum(0) ** 2 / (influence_squared**2).sum(0)
    assert np.allclose([effective[p] for p in PARAMS], kish) and np.all(kish < G)
    t = stats.t.ppf(0.975, np.maximum(kish - 1.0, 1.0))
    units = np.array([1e-3 if p == "ab" else 1.0 for p in PARAMS])
    assert np.allclose([ci[p] for p in PARAMS], t * spread * units, rtol=1e-6)
    assert np.allclose(np.diag(corr), 1.0)


def test_a_parameter_that_rests_on_one_piece_has_no_interval():
    rng = np.random.default_rng(4)
    J = rng.normal(size=(200, len(PARAMS)))
    J[40:, 0] = 0.0  # only the first piece (40 rows) sees parameter 0
    r = rng.normal(size=200)
    ci, _, _, _ = _intervals(J, [r[:40], r[40:120], r[120:]], _Scales())  # type: ignore[arg-type]
    assert np.isnan(ci["m1"]) and all(np.isfinite(ci[p]) for p in PARAMS[1:])


def test_an_interval_that_one_piece_nearly_alone_carries_is_called_what_it_is():
    """Nearly alone (a leverage just below 1, so not refused): without that piece the others
    hardly see parameter 0, the jackknife's step is huge and so is the interval, wider than the
    estimate. The fit must say so and name the piece, not pass it off as an uncertainty; the
    parameters the other pieces determine keep their intervals and raise nothing."""
    rng = np.random.default_rng(5)
    J = rng.normal(size=(200, len(PARAMS)))
    J[40:, 0] *= 1e-3  # the pieces after the first barely see parameter 0
    r = 1e-3 * rng.normal(size=200)
    parts = [r[:40], r[40:120], r[120:]]
    ci, _, _, influence = _intervals(J, parts, _Scales())  # type: ignore[arg-type]
    values = dict.fromkeys(PARAMS, 1.0)
    assert ci["m1"] > 1.0 and all(ci[p] < 1.0 for p in PARAMS[1:] if p != "ab")
    pieces = ["chirp in 5-chirp.mcap, 0.0-0.2 s", "gap in 3-gap.mcap, 0.0-0.4 s", "bump ..."]
    (warning,) = wide_interval_warnings(values, ci, influence, PARAMS, pieces)
    assert "intervals of m1 are wider than the estimates" in warning
    assert "(chirp in 5-chirp.mcap, 0.0-0.2 s)" in warning and "identify run chirp" in warning
    narrow = {p: 0.5 for p in PARAMS}
    assert wide_interval_warnings(values, narrow, influence, PARAMS, pieces) == []
    # a+b may be either sign and 0: never judged by its value
    assert wide_interval_warnings(values, {**narrow, "ab": 9.0}, influence, PARAMS, pieces) == []


def test_the_scores_are_the_robust_losss_gradient():
    """At a soft-L1 optimum of least_squares, its scaled Jacobian times the scaled residuals is
    zero (the loss's gradient), and times the raw residuals it is not: the jackknife must use the
    former when residuals reach the loss's bend (outliers on a real rig)."""
    rng = np.random.default_rng(0)
    X = rng.normal(size=(300, 3))
    y = X @ np.array([1.0, 2.0, 3.0]) + 3.0 * rng.standard_t(2, size=300)  # heavy tails
    sol = so.least_squares(
        lambda b: y - X @ b,
        np.zeros(3),
        jac=lambda b: -X,
        loss="soft_l1",
        f_scale=LOSS_SCALE_COUNTS,
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
    )
    scale = np.abs(sol.jac).sum()
    assert np.max(np.abs(sol.jac.T @ robust_residuals(sol.fun))) < 1e-8 * scale
    assert np.max(np.abs(sol.jac.T @ sol.fun)) > 1e-3 * scale


def _start(**changes: float) -> dict[str, float]:
    p = load_config().plant
    return {
        **{n: getattr(p, n) for n in PARAMS if n != "force_scale"},
        "force_scale": 1.0,
        **changes,
    }


def test_ab_of_either_sign_within_the_travel_is_a_valid_start():
    cfg = load_config()
    log = _log_of(cfg, np.zeros(SAMPLES), (0.0, 0.0, 0.0, 0.0))
    lo, hi = bounds([log])
    span = cfg.safety.travel_max_m - cfg.safety.travel_min_m
    problem = _Problem([log], _start())
    for ab in (-0.005, 0.0, 0.005, -0.9 * span):  # the mid-gap zero, against cart 2, ...
        x0 = check_start_within_bounds(problem, _start(ab=ab), lo, hi)
        assert x0[PARAMS.index("ab")] == pytest.approx(ab * 1e3)
    with pytest.raises(IdentificationError, match="zero the encoders again"):
        check_start_within_bounds(problem, _start(ab=-1.1 * span), lo, hi)


def test_estimates_on_a_bound_or_implausible_are_named():
    cfg = load_config()
    log = _log_of(cfg, np.zeros(SAMPLES), (0.0, 0.0, 0.0, 0.0))
    lo, hi = bounds([log])
    start = _start()
    problem = _Problem([log], start)
    good = problem.scaled(start)
    assert result_problems(problem.values(good), good, lo, hi, True) == []
    x = good.copy()
    x[PARAMS.index("k")] = hi[PARAMS.index("k")]  # 20 x the start: on the bound
    x[PARAMS.index("m2")] = 0.06  # 0.06 kg
    x[PARAMS.index("c")] = 0.09  # 0.9 mm for a 10 mm start
    problems = result_problems(problem.values(x), x, lo, hi, False)
    assert any("before converging" in p for p in problems)
    assert any(p.startswith("k = ") and "bound" in p for p in problems)
    assert any(p.startswith("m2 = ") and "plausible range [0.2, 10] kg" in p for p in problems)
    assert any(p.startswith("c = ") and "plausible" in p for p in problems)
    assert len(problems) == 4
