"""The fit's model extensions (ecp_rt.ident.fit.EXTENSIONS): the amplifier's lag as the period
means fed to the plain plant, against the plant's own lag; the leave-one-piece-out prediction loss
that chooses among models, against explicit refits; ``--extensions`` on the command line."""

from __future__ import annotations

import itertools
import math
from types import SimpleNamespace

import numpy as np
import pytest

from ecp_rt.cli.identify import extensions_arg
from ecp_rt.config import load_config
from ecp_rt.ident.fit import (
    EXTENSIONS,
    PARAMS,
    START_NUDGE,
    Candidate,
    FitResult,
    _intervals,
    add_model_term,
    bounds,
    fit_logs,
    lagged_command,
    leave_one_piece_out_loss,
    missing_requirement,
    model_params,
    plant_config,
    soft_l1_loss,
    value_limits,
)
from ecp_rt.ident.logs import IdentificationError
from ecp_rt.ident.report import model_description
from ecp_rt.plant.simulated import SimulatedPlant


def _chirp(n: int, rate_hz: float, amplitude: float = 2.0) -> np.ndarray:
    t = np.arange(n) / rate_hz
    return amplitude * np.sin(2.0 * math.pi * (0.5 * t + 3.0 * t * t))  # 0.5 -> 18 Hz in 3 s


def _positions(cfg, forces: np.ndarray) -> np.ndarray:
    plant = SimulatedPlant(cfg, x0=(0.0, 0.0, 0.0, 0.0, 0.0))
    out = np.empty((len(forces), 2))
    for k, f in enumerate(forces):
        plant.step(float(f))
        out[k] = plant.state[0], plant.state[2]
    return out


@pytest.mark.parametrize("lag_s", [0.5e-3, 1.2e-3])
def test_the_lag_as_period_means_follows_the_plants_own_lag(lag_s):
    """A chirp through stick-slip and the backlash's contacts: the plain plant driven by the lag's
    period means stays within a count of the plant with ``amp_lag_s`` (its closed form in the
    stages), where ignoring the lag misses by tens of counts."""
    base = load_config()
    lagged = base.with_overrides({"plant": {"amp_lag_s": lag_s}}, "lag")
    u = _chirp(3000, base.rate_hz)
    truth = _positions(lagged, u)
    means = _positions(base, lagged_command(u, lag_s, base.rate_hz))
    ignored = _positions(base, u)
    counts = base.encoder.counts_per_m
    assert np.max(np.abs(truth - means)) * counts < 1.0
    assert np.max(np.abs(truth - ignored)) * counts > 10.0


def test_the_lags_period_means_are_exact_for_a_linear_force():
    """The mean over a period of ``u + (f0 - u) exp(-t/T)``, by quadrature, with the state
    carried across periods; no lag is the command itself."""
    rate, lag = 1000.0, 0.8e-3
    u = np.array([1.0, -0.5, 0.25, 2.0, 2.0])
    out = lagged_command(u, lag, rate)
    f0, dt = 0.0, 1.0 / rate
    t = np.linspace(0.0, dt, 20001)
    for k, uk in enumerate(u):
        f = uk + (f0 - uk) * np.exp(-t / lag)
        assert out[k] == pytest.approx(np.trapezoid(f, t) / dt, rel=1e-8, abs=1e-12)
        f0 = f[-1]
    assert lagged_command(u, 0.0, rate) is u


def test_a_fitted_lag_is_not_also_the_plants():
    """The fit feeds the lag's means to a plant without one (else it would lag twice)."""
    cfg = plant_config(load_config(), {"m1": 1.0, "amp_lag_s": 1e-3}, 0.5)
    assert cfg.plant.amp_lag_s == 0.0 and cfg.plant.m1 == pytest.approx(1.5)


def test_the_leave_one_piece_out_loss_is_that_of_explicit_refits():
    """For a linear problem one Gauss-Newton step is the exact refit without a piece: the loss
    of each piece predicted by the others' estimates must equal the explicit refits'. A column
    of noise lowers the fit's own cost but not this loss: it tells evidence from overfitting."""
    rng = np.random.default_rng(5)
    sizes = rng.integers(20, 60, size=12)
    n = int(sizes.sum())
    X = rng.normal(size=(n, len(PARAMS)))
    # residuals far inside the soft-L1 loss's quadratic range: the refits are least squares
    y = X @ rng.normal(size=len(PARAMS)) + 1e-3 * rng.normal(size=n)
    edges = np.concatenate([[0], np.cumsum(sizes)])

    class Scales:
        def __init__(self, params: tuple[str, ...]) -> None:
            self.params, self.unit = params, dict.fromkeys(params, 1.0)

    def losses(design: np.ndarray, params: tuple[str, ...]) -> tuple[float, float, float]:
        theta = np.linalg.lstsq(design, y, rcond=None)[0]
        r = y - design @ theta
        parts = [r[a:b] for a, b in itertools.pairwise(edges)]
        *_, influence = _intervals(-design, parts, Scales(params))  # type: ignore[arg-type]
        explicit = 0.0
        for a, b in itertools.pairwise(edges):
            keep = np.r_[0:a, b:n]
            t_out = np.linalg.lstsq(design[keep], y[keep], rcond=None)[0]
            explicit += soft_l1_loss(y[a:b] - design[a:b] @ t_out)
        return soft_l1_loss(r), leave_one_piece_out_loss(-design, parts, influence), explicit

    cost, loo, explicit = losses(X, PARAMS)
    assert loo == pytest.approx(explicit, rel=1e-6)
    noise = np.column_stack([X, rng.normal(size=n)])
    cost_more, loo_more, explicit_more = losses(noise, (*PARAMS, "noise"))
    assert loo_more == pytest.approx(explicit_more, rel=1e-6)
    assert cost_more < cost and loo_more > loo


def test_each_extension_has_bounds_starts_and_keys_of_the_plant():
    """The fit's bounds of an extended model: the plain model's, then each extension's limits
    in its own unit, with its starts strictly inside (the solver starts there)."""
    cfg = load_config()
    log = SimpleNamespace(config=cfg)  # what bounds() reads of a log
    plain_lo, plain_hi = bounds([log])  # type: ignore[list-item]
    for ext in EXTENSIONS.values():
        model = (ext.name,) if ext.requires is None else (ext.requires, ext.name)
        params = model_params(model)
        assert params[: len(PARAMS)] == PARAMS and params[-len(ext.params) :] == ext.params
        lo, hi = bounds([log], params)  # type: ignore[list-item]
        assert np.array_equal(lo[: len(PARAMS)], plain_lo)
        assert np.array_equal(hi[: len(PARAMS)], plain_hi)
        for i, (p, start) in enumerate(zip(ext.params, ext.starts(cfg.plant), strict=True)):
            assert value_limits(p) == ext.limits and hasattr(cfg.plant, p)
            j = len(params) - len(ext.params) + i
            assert lo[j] * ext.unit == pytest.approx(ext.limits[0])
            assert lo[j] < start / ext.unit < hi[j]


def test_each_extension_starts_where_it_leaves_the_model_as_it_was():
    """So that a model cannot end worse than the one it nests: the starts are the plant's own
    defaults (which the configuration documents as 'off', bit for bit the plain plant), moved
    at most START_NUDGE of the range inside a bound the default lies on."""
    defaults = load_config().plant
    configured = load_config().with_overrides({"plant": {"stribeck_v1": 0.008}}, "t").plant
    for ext in EXTENSIONS.values():
        lo, hi = ext.limits
        for p, start, other in zip(
            ext.params, ext.starts(defaults), ext.starts(configured), strict=True
        ):
            off = getattr(defaults, p)
            assert abs(start - off) <= START_NUDGE * (hi - lo) * (1 + 1e-12)
            assert lo < start < hi
            assert other == (0.008 if p == "stribeck_v1" else start)  # the logs' configuration


def test_the_extensions_argument():
    assert extensions_arg("auto") == "auto" and extensions_arg("none") == "none"
    assert extensions_arg("lag, static") == ("lag", "static")
    assert extensions_arg("static,stribeck") == ("static", "stribeck")
    with pytest.raises(Exception, match="names from lag, static, asymmetry, stribeck"):
        extensions_arg("lag,stiction")
    with pytest.raises(Exception, match="stribeck needs static too"):
        extensions_arg("lag,stribeck")


def test_a_model_that_lacks_a_required_extension_is_refused():
    assert missing_requirement(("static", "stribeck")) is None
    assert "needs static" in (missing_requirement(("stribeck",)) or "")
    with pytest.raises(IdentificationError, match="stribeck needs static"):
        fit_logs([], {}, extensions=("stribeck",))


def test_the_help_names_every_extension(capsys):
    from ecp_rt.cli.main import main

    with pytest.raises(SystemExit):
        main(["identify", "fit", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for ext in EXTENSIONS.values():
        assert f"{ext.name} ({', '.join(ext.params)}" in text


def _result(values: dict[str, float], ci: dict[str, float]) -> FitResult:
    n = len(values)
    return FitResult(values, dict(ci), dict.fromkeys(values, 5.0), np.eye(n), {}, {})


def test_the_model_term_widens_the_intervals_by_how_far_the_estimates_moved():
    values = {p: 1.0 for p in PARAMS}
    result = _result(values, dict.fromkeys(PARAMS, 0.03))
    other = {**values, "m1": 1.04, "k": 0.99}
    add_model_term(result, other)
    assert result.ci95["m1"] == pytest.approx(0.05) and result.model_term["m1"] == pytest.approx(
        0.04
    )
    assert result.ci95["k"] == pytest.approx(math.hypot(0.03, 0.01))
    assert result.ci95["m2"] == pytest.approx(0.03) and result.model_term["m2"] == 0.0
    assert "the intervals include the model term" in model_description(result)
    plain = _result(values, dict.fromkeys(PARAMS, 0.03))
    add_model_term(plain, None)  # nothing to compare with: the jackknife's alone
    assert plain.model_term == {} and plain.ci95["m1"] == 0.03
    assert model_description(plain).startswith("the plain model (")


def test_the_model_line_says_what_was_chosen_and_what_was_tried():
    values = {p: 1.0 for p in model_params(("static",))}
    result = _result(values, dict.fromkeys(values, 0.01))
    result.extensions = ("static",)
    result.candidates = [Candidate((), 10.0, True), Candidate(("static",), 5.0, True, True)]
    meaning = EXTENSIONS["static"].meaning
    assert f"with static ({meaning}), chosen by its leave-one-piece-out" in (
        model_description(result)
    )
    result.candidates = []
    assert model_description(result).endswith(f"with static ({meaning}) (as asked)")
    plain = _result({p: 1.0 for p in PARAMS}, dict.fromkeys(PARAMS, 0.01))
    plain.candidates = [Candidate((), 10.0, True, True), Candidate(("lag",), 9.9, True)]
    assert "no extension predicted the pieces better by the margin (lag tried)" in (
        model_description(plain)
    )
