"""Controllers: exact discretization, agreement with an independent linear simulation, saturation,
PI."""

import numpy as np
import pytest
import scipy.signal as sig

from ecp_rt.config import load_config
from ecp_rt.control import HinfController, PIController, zoh_discretize
from ecp_rt.design import design_from_config


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def design(cfg):
    return design_from_config(cfg)


def test_zoh_discretization_matches_scipy():
    F = np.array([[0.0, 1.0], [-4000.0, -90.0]])
    Phi, Gam = zoh_discretize(F, 1e-3)
    ref = sig.cont2discrete((F, np.eye(2), np.eye(2), np.zeros((2, 2))), 1e-3, method="zoh")
    assert np.allclose(Phi, ref[0]) and np.allclose(Gam, ref[1])


def closed_loop_matrix(ctrl: HinfController, design, rate):
    """Discrete closed loop of the linear plant (x1, x2, x4, x5; x3 is the controller's integral)
    and the controller."""
    m = design.model
    # regulator gains, applied by the controller (eq 38 puts them inside f1)
    lam = ctrl.coefficients.K_total - design.K
    A_plant = m.A + m.B2 @ lam
    keep = [0, 1, 3, 4]
    A4 = A_plant[np.ix_(keep, keep)]
    assert np.allclose(A_plant[keep, 2], 0)  # the physical plant does not depend on x3
    Ad, Bd = zoh_discretize(A4, 1.0 / rate)
    Bd = Bd @ m.B2[keep]
    C = (m.C2 * m.noise_level_m)[:, keep]
    Ge = ctrl.coefficients.Gamma @ design.L
    top = np.hstack([Ad, -Bd @ ctrl.coefficients.K_total])
    bottom = np.hstack([Ge @ C, ctrl.coefficients.Phi])
    return np.vstack([top, bottom])


@pytest.mark.parametrize("rate", [1000.0, 500.0, 200.0])
def test_discretized_loop_is_stable_at_rate(cfg, design, rate):
    ctrl = HinfController(design, cfg, nonlinear_terms=False, rate_hz=rate)
    assert ctrl.coefficients.spectral_radius < 1.0
    radius = np.max(np.abs(np.linalg.eigvals(closed_loop_matrix(ctrl, design, rate))))
    assert radius < 1.0


@pytest.mark.parametrize("integral", ["filter", "measured"])
def test_nominal_controller_equals_independent_linear_simulation(cfg, integral):
    cfg = cfg.with_overrides({"controller": {"integral": integral}})
    design = design_from_config(cfg)
    ctrl = HinfController(design, cfg, nonlinear_terms=False)
    rng = np.random.default_rng(7)
    n = 400
    y = np.column_stack(
        [cfg.qdi + 1e-3 * rng.standard_normal(n), cfg.qdo + 1e-3 * rng.standard_normal(n)]
    )
    tau = np.array([ctrl.step(*row).tau for row in y])
    assert np.max(np.abs(tau)) < cfg.force_limit_n  # stays linear
    e = y - [cfg.qdi, cfg.qdo]
    Ge = ctrl.coefficients.Gamma @ design.L
    m1 = cfg.plant.m1
    xi, integ, ref = np.zeros(5), 0.0, []
    for k in range(n):
        used = xi.copy()
        if integral == "measured":
            used[2] = integ
            integ += e[k, 1] / cfg.rate_hz
        tau_k = -(ctrl.coefficients.K_total @ used)[0]
        ref.append(tau_k)
        # the filter's own model assumed -K xi; the difference enters as a force on cart 1
        xi = (
            ctrl.coefficients.Phi @ xi
            + Ge @ e[k]
            + ctrl.coefficients.Gamma[:, 1] * (tau_k + (ctrl.coefficients.K_total @ xi)[0]) / m1
        )
    assert np.allclose(tau, ref, rtol=1e-9, atol=1e-12)


def test_force_is_saturated_and_filter_sees_applied_force(cfg, design):
    ctrl = HinfController(design, cfg)
    outs = [ctrl.step(cfg.qdi - 0.5, cfg.qdo - 0.5) for _ in range(50)]
    assert max(abs(o.tau) for o in outs) == pytest.approx(cfg.force_limit_n)
    assert max(abs(o.tau_cmd) for o in outs) > cfg.force_limit_n
    assert all(o.tau_cmd == pytest.approx(o.tau_d + o.u) for o in outs)


def test_filter_holds_a_stuck_cart_at_rest(cfg, design):
    """At rest at the set point, the friction-aware filter settles with zero velocity estimates."""
    ctrl = HinfController(design, cfg)
    for _ in range(3000):
        o = ctrl.step(cfg.qdi, cfg.qdo)
    assert abs(o.xi[1]) < 1e-9 and abs(o.xi[4]) < 1e-9
    assert abs(o.tau) < 1e-6


def test_reset_restores_initial_state(cfg, design):
    ctrl = HinfController(design, cfg)
    first = [ctrl.step(cfg.qdi - 0.01, cfg.qdo - 0.01) for _ in range(20)]
    ctrl.reset()
    again = [ctrl.step(cfg.qdi - 0.01, cfg.qdo - 0.01) for _ in range(20)]
    assert first == again


def test_pi_law_and_anti_windup(cfg):
    pi = PIController(cfg)
    o = pi.step(0.0, cfg.qdo - 0.02)
    assert o.tau == pytest.approx(0.5 * 0.02)  # P acts on x4 = -0.02 m; integral still empty
    o = pi.step(0.0, cfg.qdo - 0.02)
    assert o.tau == pytest.approx(0.5 * 0.02 + 0.01 * 0.02 * 1e-3)
    big = PIController(cfg.with_overrides({"pi": {"kp": 1e4, "ki": 1e4}}))
    for _ in range(1000):
        o = big.step(0.0, cfg.qdo - 0.02)
    assert o.tau == cfg.force_limit_n
    assert big._integral == pytest.approx(0.0)  # saturated from the first sample: no wind-up


def test_filter_init_from_measurement_is_bumpless(cfg):
    cfg_m = cfg.with_overrides({"controller": {"filter_init": "measurement", "integral": "filter"}})
    design = design_from_config(cfg_m)
    ctrl = HinfController(design, cfg_m)
    o = ctrl.step(cfg.qdi - 0.03, cfg.qdo - 0.02)
    assert o.xi == (-0.03, 0.0, 0.0, -0.02, 0.0)
    assert o.tau_cmd == pytest.approx(
        -(ctrl.coefficients.K_total[0, 0] * -0.03 + ctrl.coefficients.K_total[0, 3] * -0.02)
    )
    zero = HinfController(design, cfg)  # default: xi(0) = 0 as in the paper
    assert zero.step(cfg.qdi - 0.03, cfg.qdo - 0.02).tau == 0.0


def test_pid_law_velocity_filter_and_anti_windup(cfg):
    import math

    from ecp_rt.control import PIDController

    pid_cfg = cfg.with_overrides(
        {"pid": {"kp": 100.0, "ki": 10.0, "kd": 5.0, "velocity_filter_hz": 20.0}}
    )
    pid = PIDController(pid_cfg)
    o = pid.step(0.0, cfg.qdo - 0.01)  # first sample: no velocity yet, integral empty
    assert o.tau == pytest.approx(100.0 * 0.01) and o.xi[4] == 0.0
    # cart 2 moving at +0.1 m/s: the filtered velocity approaches it with the filter's pole
    alpha = math.exp(-2.0 * math.pi * 20.0 * 1e-3)
    y, v = cfg.qdo - 0.01, 0.0
    for _ in range(20):
        y += 0.1e-3
        o = pid.step(0.0, y)
        v = alpha * v + (1.0 - alpha) * 0.1
    assert o.xi[4] == pytest.approx(v, rel=1e-9) and 0.99 * 0.1 > v > 0.9 * 0.1
    integral = o.xi[2]
    assert o.tau_cmd == pytest.approx(-(100.0 * (y - cfg.qdo) + 10.0 * integral + 5.0 * v))
    # no derivative kick: a set-point change does not jump the velocity estimate
    moved = PIDController(pid_cfg.with_overrides({"setpoint": {"qdo": cfg.qdo + 0.01}}))
    moved.step(0.0, y)
    assert moved.step(0.0, y).xi[4] == 0.0
    big = PIDController(pid_cfg.with_overrides({"pid": {"kp": 1e5}}))
    for _ in range(500):
        o = big.step(0.0, cfg.qdo - 0.02)
    assert o.tau == cfg.force_limit_n and big._integral == 0.0  # saturated: no wind-up


def test_contact_setpoint_moves_cart_1_to_the_pushing_edge(cfg):
    contact = cfg.with_overrides({"controller": {"cart1_setpoint": "contact"}})
    design = design_from_config(contact)
    ctrl = HinfController(design, contact)
    half, h = 0.5 * cfg.plant.c, contact.controller.contact_hysteresis_m
    # cart 2 short of its set point: cart 1's set point is the forward contact, qdi + c/2
    ctrl.step(cfg.qdi + half, cfg.qdo - 0.01)
    assert ctrl._side == 1.0
    x1_before = ctrl._xi[0]
    # inside the hysteresis band nothing changes; past it, the side flips and x1 is re-measured
    ctrl.step(cfg.qdi, cfg.qdo + 0.5 * h)
    assert ctrl._side == 1.0
    x1_mid = ctrl._xi[0]
    ctrl.step(cfg.qdi, cfg.qdo + 2.0 * h)
    assert ctrl._side == -1.0
    centre = HinfController(
        design, contact.with_overrides({"controller": {"cart1_setpoint": "centre"}})
    )
    assert centre._seek_contact is False
    assert x1_before != x1_mid  # the filter moved on; the flip itself shifts x1 by +c
    ctrl2 = HinfController(design, contact)
    ctrl2.step(cfg.qdi + half, cfg.qdo - 0.01)
    ctrl2.step(cfg.qdi, cfg.qdo + 0.5 * h)
    before_flip = list(ctrl2._xi)
    ctrl2._contact_side(cfg.qdo + 2.0 * h - cfg.qdo)
    assert ctrl2._xi[0] - before_flip[0] == pytest.approx(2.0 * half)
