"""Controllers: exact discretization, agreement with an independent linear simulation, saturation,
PI."""

import numpy as np
import pytest
import scipy.signal as sig

from ecp_rt.config import PAPER_STRUCTURE, load_config
from ecp_rt.control.controllers import HinfController, PIController, zoh_discretize
from ecp_rt.design.hinf import design_from_config
from ecp_rt.sweep.runner import run_one
from ecp_rt.sweep.spec import RunSpec


@pytest.fixture(scope="module")
def cfg():
    """The paper's controller structure: the tests below check the law's parts one at a time."""
    return load_config().with_overrides(PAPER_STRUCTURE)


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


@pytest.mark.parametrize("scale", [0.0, 0.5])
def test_filter_friction_scale_is_the_friction_the_filter_assumes(cfg, design, scale):
    """controller.filter_friction_scale scales Fc1, Fc2 inside the filter and nowhere else: the
    same run as a filter told a rig with those friction levels, and a different one from the full
    levels (the measurements are a stick-slip approach, where the friction term is active)."""
    told = cfg.with_overrides(
        {
            "plant": {"fc1": scale * cfg.plant.fc1, "fc2": scale * cfg.plant.fc2},
            "controller": {"filter_friction_scale": 1.0},
        }
    )
    scaled = cfg.with_overrides({"controller": {"filter_friction_scale": scale}})
    full = cfg.with_overrides({"controller": {"filter_friction_scale": 1.0}})
    positions = [(cfg.qdi - 0.02 + 1e-5 * i, cfg.qdo - 0.02 + 5e-6 * i) for i in range(400)]

    def forces(c):
        ctrl = HinfController(design, c)
        return [ctrl.step(*y).tau for y in positions]

    assert forces(scaled) == forces(told)
    assert forces(scaled) != forces(full)


def test_the_filters_friction_ranges_are_the_configured_levels_by_direction():
    """filter_friction against docs/simulation.md's law: sliding forwards the friction is
    -Fc (1 + a), backwards +Fc (1 - a); held at rest r times those; "coulomb" is +-Fc both ways."""
    from ecp_rt.control.controllers import filter_friction

    fc, a, r, m = 2.0, 0.1, 1.5, 0.5
    held = filter_friction(fc, a, r, m, "stiction")
    assert held.sliding == pytest.approx((-fc * 1.1 / m, fc * 0.9 / m))
    assert held.held == pytest.approx((-r * fc * 1.1 / m, r * fc * 0.9 / m))
    plain = filter_friction(fc, a, r, m, "coulomb")
    assert plain.sliding == plain.held == (-fc / m, fc / m)


def test_a_stiction_filter_without_stiction_is_the_coulomb_filter(cfg, design):
    """filter_friction_law = "stiction" on a configuration with fs_ratio 1 and no asymmetry gives
    the eq 39 filter's forces bit for bit; with a static level it is another filter."""
    positions = [(cfg.qdi - 0.02 + 1e-5 * i, cfg.qdo - 0.02 + 5e-6 * i) for i in range(400)]
    plant = {"fs_ratio1": 1.0, "fs_ratio2": 1.0, "fc_asym1": 0.0, "fc_asym2": 0.0}

    def forces(law, **rig):
        c = cfg.with_overrides(
            {"plant": {**plant, **rig}, "controller": {"filter_friction_law": law}}
        )
        ctrl = HinfController(design, c)
        return [ctrl.step(*y).tau for y in positions]

    assert forces("stiction") == forces("coulomb")
    assert forces("stiction", fs_ratio1=1.4, fs_ratio2=1.4) != forces("coulomb")
    assert forces("coulomb", fs_ratio1=1.4, fc_asym2=0.1) == forces("coulomb")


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

    from ecp_rt.control.controllers import PIDController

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


def contact_controller(cfg, **controller):
    """A contact-seeking H-infinity controller on ``cfg`` with these [controller] keys."""
    contact = cfg.with_overrides({"controller": {"cart1_setpoint": "contact", **controller}})
    return HinfController(design_from_config(contact), contact), contact


def test_contact_setpoint_changes_sides_past_the_hysteresis_along_a_path(cfg):
    ctrl, contact = contact_controller(cfg)
    ctl = contact.controller
    offset = ctl.contact_fraction * 0.5 * cfg.plant.c
    # cart 2 short of its set point: cart 1's set point on the pushing side, qdi + offset
    ctrl.step(cfg.qdi, cfg.qdo - 0.01)
    assert ctrl._side == 1.0 and ctrl._shift == pytest.approx(offset)
    # cart 2 past it within the hysteresis: no change; past the hysteresis: the other side
    ctrl.step(cfg.qdi, cfg.qdo + 0.5 * ctl.contact_hysteresis_m)
    assert ctrl._side == 1.0
    # the set point crosses the gap along its path, and the filter's x1 moves with it
    shifts = []
    for _ in range(round(ctl.contact_crossing_s * cfg.rate_hz) + 2):
        ctrl.step(cfg.qdi, cfg.qdo + 2.0 * ctl.contact_hysteresis_m)
        shifts.append(ctrl._shift)
    assert ctrl._side == -1.0
    assert shifts[-1] == pytest.approx(-offset) and np.all(np.diff(shifts) <= 1e-15)
    steps = np.abs(np.diff([offset, *shifts]))
    assert steps.max() < 2.0 * (2.0 * offset) / (ctl.contact_crossing_s * cfg.rate_hz)
    centre = HinfController(design_from_config(cfg), cfg)
    assert centre._seek_contact is False


def test_contact_setpoint_parks_cart_1_once_cart_2_is_in_the_dead_band(cfg):
    ctrl, contact = contact_controller(
        cfg, integral_deadband_m=1e-4, integral_reset_on_crossing=False
    )
    ctrl.step(cfg.qdi, cfg.qdo - 0.01)
    for _ in range(100):  # cart 2 short by 1 mm: the integral grows
        ctrl.step(cfg.qdi, cfg.qdo - 1e-3)
    assert ctrl._integral < 0.0 and ctrl._side == 1.0
    ctrl.step(cfg.qdi, cfg.qdo - 0.5e-4)  # within the dead band
    assert ctrl._side == 0.0 and ctrl._integral == 0.0
    for _ in range(round(contact.controller.contact_crossing_s * cfg.rate_hz) + 1):
        ctrl.step(cfg.qdi, cfg.qdo - 0.5e-4)
    assert ctrl._shift == pytest.approx(0.0, abs=1e-15)  # parked at the centre of the gap


def test_the_dead_band_stops_the_integral_and_a_crossing_empties_it(cfg):
    design = design_from_config(cfg)
    banded = cfg.with_overrides({"controller": {"integral_deadband_m": 1e-4}})
    ctrl = HinfController(design, banded)
    for _ in range(50):
        ctrl.step(cfg.qdi, cfg.qdo - 0.5e-4)
    assert ctrl._integral == 0.0
    for _ in range(50):
        ctrl.step(cfg.qdi, cfg.qdo - 2e-4)
    assert ctrl._integral == pytest.approx(-50 * 2e-4 / cfg.rate_hz)
    resetting = cfg.with_overrides({"controller": {"integral_reset_on_crossing": True}})
    ctrl = HinfController(design, resetting)
    for _ in range(50):
        ctrl.step(cfg.qdi, cfg.qdo - 2e-4)
    assert ctrl._integral < 0.0
    ctrl.step(cfg.qdi, cfg.qdo + 1e-5)  # cart 2 crossed: emptied, then this sample's rectangle
    assert ctrl._integral == pytest.approx(1e-5 / cfg.rate_hz)


def test_the_soft_start_begins_at_cart_2_and_feeds_the_path_forward(cfg):
    design = design_from_config(cfg)
    ramp = cfg.with_overrides({"controller": {"setpoint_ramp_s": 1.0}})
    ctrl = HinfController(design, ramp)
    first = ctrl.step(cfg.qdi - 0.02, cfg.qdo - 0.02)  # both carts 2 cm short, at rest
    assert first.tau == 0.0  # on the reference, the filter at zero: nothing to correct
    # the same errors to the reference with and without the path's motion: the forces differ by
    # the feed-forward of the path, (m1 + m2) a + (sigma1 + sigma2) v
    from ecp_rt.control.reference import SoftStart

    point = SoftStart(-0.02, 1.0).at(1e-3)
    still = HinfController(design, ramp)
    still.step(cfg.qdi - 0.02, cfg.qdo - 0.02)
    still._path = SoftStart(0.0, 0.0)  # the same state, a reference at rest on the set point
    still._xi = list(ctrl._xi)
    moving = ctrl.step(cfg.qdi - 0.02 + point.offset + 0.02, cfg.qdo + point.offset)
    resting = still.step(cfg.qdi, cfg.qdo)
    m = cfg.plant
    ff = (m.m1 + m.m2) * point.acceleration + (m.sigma01 + m.sigma02) * point.velocity
    assert ff > 0.0 and moving.tau_cmd - resting.tau_cmd == pytest.approx(ff, rel=1e-9)


@pytest.mark.parametrize("start, side", [(-0.02, 1.0), (0.02, -1.0)])
def test_with_a_soft_start_cart_1_starts_on_the_side_from_which_it_pushes(cfg, start, side):
    """The soft start begins at cart 2 (its error to the reference is 0 at the first sample), so
    the first side comes from cart 2's error to the set point: short of it, cart 1 pushes from
    below (+1); past it, from above (-1), with no crossing of the gap at the second sample."""
    ctrl, contact = contact_controller(cfg, setpoint_ramp_s=1.0)
    ctrl.step(cfg.qdi + start, cfg.qdo + start)
    assert ctrl._side == side
    assert ctrl._shift == pytest.approx(
        side * contact.controller.contact_fraction * 0.5 * cfg.plant.c
    )
    ctrl.step(cfg.qdi + start, cfg.qdo + start)
    assert ctrl._side == side


def test_learned_edges_keep_cart_1_off_the_spring_of_a_gap_smaller_than_configured():
    """A rig of the population sweep with two thirds of the configured gap (a + b kept), under the
    paper's perturbation: with the believed edges cart 1's set point on the far side lies inside
    the spring and the carts never settle; with the edges learned from cart 2's starts they do."""
    rig = (
        ("plant.fc1", 0.162),
        ("plant.fc2", 0.117),
        ("plant.m1", 1.495),
        ("plant.m2", 0.949),
        ("plant.sigma01", 1.68),
        ("plant.sigma02", 1.49),
        ("plant.k", 455.0),
        ("plant.c", 0.0067),
        ("start.x4", 0.028),
        ("start.gap", 0.08),
    )
    rows = {}
    for learn in (False, True):
        nominal = load_config().with_overrides({"controller": {"contact_learn_edges": learn}}).data
        spec = RunSpec(0, 0, "hinf", "perturbed", 20.0, 5e-4, nominal, rig, 1)
        rows[learn] = run_one(spec)
    assert rows[False]["settling_time_s"] is None and rows[False]["residual_p2p_m"] > 2e-3
    assert rows[True]["settling_time_s"] < 10.0 and rows[True]["residual_p2p_m"] < 2e-4


def test_a_parked_cart_1_stays_parked_at_the_dead_bands_edge(cfg):
    """Cart 2 resting just past the dead band, with encoder noise across its edge: cart 1 stays
    at the centre until cart 2 is the hysteresis beyond it."""
    ctrl, contact = contact_controller(cfg)
    ctl = contact.controller
    ctrl.step(cfg.qdi, cfg.qdo - 0.01)
    ctrl.step(cfg.qdi, cfg.qdo - 0.5 * ctl.integral_deadband_m)
    assert ctrl._side == 0.0
    for i in range(200):
        wobble = (0.8 if i % 2 else 1.2) * ctl.integral_deadband_m
        ctrl.step(cfg.qdi, cfg.qdo - wobble)
        assert ctrl._side == 0.0
    ctrl.step(cfg.qdi, cfg.qdo - 1.01 * (ctl.integral_deadband_m + ctl.contact_hysteresis_m))
    assert ctrl._side == 1.0


def test_learned_edges_only_ever_pull_cart_1s_set_point_in_from_the_spring():
    ctrl, contact = contact_controller(load_config())
    f, half = contact.controller.contact_fraction, 0.5 * contact.plant.c
    believed = ctrl._target_shifts()
    assert believed == pytest.approx({1.0: f * half, -1.0: -f * half, 0.0: 0.0})
    edges = ctrl._edges
    edges.lower -= 0.006  # a larger gap, learned on the far side: nothing moves
    assert ctrl._target_shifts() == pytest.approx(believed)
    edges.lower += 0.006 + 0.004  # a gap of 6 mm instead of 10: the far side's set point moves in
    learned_half = edges.half_gap
    far = ctrl._target_shift(-1.0) + (ctrl.qdi - ctrl.qdo)
    assert far == pytest.approx(edges.lower + (1.0 - f) * learned_half)
    assert edges.lower < far < edges.upper
    assert ctrl._target_shift(1.0) == pytest.approx(believed[1.0])  # the near side stays
    parked = ctrl._target_shift(0.0) + (ctrl.qdi - ctrl.qdo)
    assert edges.lower < parked < edges.upper
