"""The exact one-period steps of the plant (ecp_rt.plant.exact) against its located sub-steps:
the same events in the same order, the same trajectories, on the nominal rig and on a population
of rigs; a sinusoidal disturbance integrated exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ecp_rt.config import PAPER_STRUCTURE, RigConfig, load_config
from ecp_rt.control.registry import make_controller
from ecp_rt.plant.exact import ExactModes
from ecp_rt.plant.scenarios import SCENARIOS, SinusoidalDisturbance
from ecp_rt.plant.simulated import SimulatedPlant

BASE = load_config().with_overrides(PAPER_STRUCTURE)  # the controller these runs were checked with


def closed_loop(cfg: RigConfig, scenario: str, exact: bool, seconds: float = 6.0):
    """States and events of the H-infinity closed loop, with or without the exact steps."""
    plant = SimulatedPlant(cfg, disturbance=SCENARIOS[scenario].disturbance)
    if not exact:
        plant._exact = None  # the located sub-steps for every period
    assert (plant._exact is not None) == exact
    controller = make_controller("hinf", BASE)
    states = []
    for _ in range(round(seconds * cfg.rate_hz)):
        plant.step(controller.step(*plant.measure()).tau)
        states.append(plant.state)
    return np.array(states), list(plant.events), plant.event_count


def assert_same_run(cfg: RigConfig, scenario: str) -> None:
    """The same events and states, to round-off without a disturbance; with one, to the sub-steps'
    midpoint hold of it (an O(h^2) error, ~5e-9 m over a run, shifting slow events by < 1 us)."""
    tol_m, tol_t = (1e-12, 1e-9) if scenario == "unperturbed" else (2e-8, 1e-6)
    a_states, a_events, a_count = closed_loop(cfg, scenario, exact=True)
    b_states, b_events, b_count = closed_loop(cfg, scenario, exact=False)
    assert a_count == b_count and [(e.cart, e.kind) for e in a_events] == [
        (e.cart, e.kind) for e in b_events
    ]
    assert max(abs(x.t - y.t) for x, y in zip(a_events, b_events, strict=True)) < tol_t
    diff = np.abs(a_states - b_states).max(axis=0)
    assert diff[0] < tol_m and diff[2] < tol_m, diff


@pytest.mark.parametrize("scenario", ["unperturbed", "perturbed"])
def test_the_nominal_rig_runs_the_same_with_exact_steps(scenario: str) -> None:
    assert_same_run(BASE, scenario)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(6))
def test_a_population_of_rigs_runs_the_same_with_exact_steps(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p = BASE.plant
    plant = {
        "m1": p.m1 * rng.uniform(0.8, 1.2),
        "m2": p.m2 * rng.uniform(0.8, 1.2),
        "fc1": p.fc1 * rng.uniform(0.5, 1.5),
        "fc2": p.fc2 * rng.uniform(0.5, 1.5),
        "sigma01": p.sigma01 * rng.uniform(0.7, 1.3),
        "sigma02": p.sigma02 * rng.uniform(0.7, 1.3),
        "k": p.k * rng.uniform(0.7, 1.3),
        "c": p.c * rng.uniform(0.5, 2.0),
    }
    x4 = rng.uniform(-0.03, 0.0)
    cfg = BASE.with_overrides(
        {"plant": plant, "initial": {"x0": [x4 - 0.01, 0.0, 0.0, x4, 0.0]}}, "random rig"
    )
    assert_same_run(cfg, "perturbed" if seed % 2 else "unperturbed")


def test_a_sinusoidal_force_is_integrated_exactly() -> None:
    """Both carts engaged and sliding, frictionless, under w = (0.3 sin(7 t + 0.4), 0.2 sin(7 t)),
    starting near the contact's equilibrium so that it never releases: a linear system, solved here
    by an independent high-order ODE solver."""
    cfg = BASE.with_overrides(
        {"plant": {"fc1": 0.0, "fc2": 0.0, "c": 0.002}, "initial": {"x0": [0.0] * 5}}, "test"
    )
    w = SinusoidalDisturbance(omega=7.0, amplitudes=(0.3, 0.2), phases=(0.4, 0.0))
    plant = SimulatedPlant(cfg, x0=[0.0021, 0.0, 0.0, 0.0, 0.0], disturbance=w)
    assert plant._exact is not None
    p = cfg.plant
    off, half = p.ab + p.c / 2, p.c / 2

    def rhs(t: float, x: np.ndarray) -> list[float]:
        qi, vi, qo, vo = x
        d = qi - qo + off
        tr = p.k * (d - math.copysign(half, d)) if abs(d) > half else 0.0
        w1, w2 = w(t)
        return [vi, (1.0 - tr - p.sigma01 * vi + w1) / p.m1, vo, (tr - p.sigma02 * vo + w2) / p.m2]

    n = 2000
    states = []
    for _ in range(n):
        plant.step(1.0)
        states.append(plant.state)
    start = list(SimulatedPlant(cfg, x0=[0.0021, 0, 0, 0, 0]).state)
    times = np.arange(1, n + 1) * plant.dt
    ref = solve_ivp(rhs, (0.0, times[-1]), start, "DOP853", times, rtol=1e-13, atol=1e-15)
    err = np.abs(np.array(states) - ref.y.T).max(axis=0)
    assert plant.event_count == 0  # engaged throughout
    assert err[0] < 1e-12 and err[2] < 1e-12, err  # the sub-steps' midpoint hold: ~5e-10 here


def test_only_a_sinusoid_or_no_disturbance_takes_exact_steps() -> None:
    assert SimulatedPlant(BASE)._exact is not None
    assert SimulatedPlant(BASE, disturbance=lambda t: (0.1, 0.0))._exact is None
    smooth = BASE.with_overrides({"simulation": {"backlash_model": "smooth"}})
    assert SimulatedPlant(smooth)._exact is None


def test_a_mode_too_fast_for_the_period_is_left_to_the_sub_steps() -> None:
    assert ExactModes(1.0, 1.0, 1.0, 1.0, 400.0, 1e-3, None).resolves_contact
    assert not ExactModes(1.0, 1.0, 1.0, 1.0, 4e5, 1e-3, None).resolves_contact
    stiff = BASE.with_overrides({"plant": {"k": 4e5}})
    assert SimulatedPlant(stiff)._exact is None


def test_carts_held_by_friction_under_the_disturbance_stay_exactly_where_they_are() -> None:
    """The paper's 0.2 N perturbation on a cart 1 whose Coulomb level is 0.3 N, no command, both
    carts at rest in the gap: every period leaves the state bit for bit unchanged, with the exact
    steps (which skip the propagator there) and with the located sub-steps."""
    cfg = BASE.with_overrides({"initial": {"x0": [0.0, 0.0, 0.0, 0.0, 0.0]}}, "at rest")
    assert SCENARIOS["perturbed"].disturbance is not None
    for exact in (True, False):
        plant = SimulatedPlant(cfg, disturbance=SCENARIOS["perturbed"].disturbance)
        if not exact:
            plant._exact = None
        start = plant.state
        for _ in range(2000):
            plant.step(0.0)
            assert plant.state == start
        assert plant.event_count == 0
