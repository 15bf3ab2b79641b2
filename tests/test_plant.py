"""Tests of the simulated plant against closed-form solutions, invariants and the interface
contract."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from ecp_rt.config import load_config
from ecp_rt.design import model
from ecp_rt.plant.simulated import PlantEvent, SimulatedPlant

BASE = load_config()


def cfg_with(plant=None, sim=None, **sections):
    over = dict(sections)
    if plant:
        over["plant"] = plant
    if sim:
        over["simulation"] = sim
    return BASE.with_overrides(over) if over else BASE


FRICTIONLESS = {"sigma01": 0.0, "sigma02": 0.0, "fc1": 0.0, "fc2": 0.0}


def run(
    plant: SimulatedPlant, n: int, force: float = 0.0
) -> list[tuple[float, float, float, float]]:
    out = []
    for _ in range(n):
        plant.step(force)
        out.append(plant.state)
    return out


def block_exact(t: float, v0: float, m: float, s: float, fc: float) -> tuple[float, float]:
    """Position change and velocity of a block sliding forwards (v0 > 0) under m v' = -s v - fc."""
    a = fc / s
    e = math.exp(-s * t / m)
    return (v0 + a) * (m / s) * (1.0 - e) - a * t, (v0 + a) * e - a


# ---------------------------------------------------------------------------- interface basics


def test_initial_state_maps_error_coordinates_to_physical():
    p = SimulatedPlant(BASE)
    x1, _, _, x4, _ = BASE.initial.x0
    qi, vi, qo, vo = p.state
    assert qi == pytest.approx(x1 + BASE.qdi, abs=1e-15)
    assert qo == pytest.approx(x4 + BASE.qdo, abs=1e-15)
    assert vi == vo == 0.0
    assert p.error_state() == pytest.approx((x1, 0.0, x4, 0.0), abs=1e-15)
    assert p.t == 0.0 and p.dt == pytest.approx(1e-3)
    p2 = SimulatedPlant(BASE, x0=[0.001, 0.2, 123.0, -0.002, -0.1])
    assert p2.error_state() == pytest.approx((0.001, 0.2, -0.002, -0.1), abs=1e-15)


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError, match="x0"):
        SimulatedPlant(BASE, x0=[0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="x0"):
        SimulatedPlant(BASE, x0=[0.0, math.nan, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="rate_hz"):
        SimulatedPlant(BASE, rate_hz=0.0)
    p = SimulatedPlant(BASE, disturbance=lambda t: (math.nan, 0.0))
    with pytest.raises(ValueError, match="disturbance"):
        p.step(0.0)


def test_rate_override_sets_period_and_time():
    p = SimulatedPlant(BASE, rate_hz=250.0)
    assert p.dt == pytest.approx(4e-3)
    run(p, 7)
    assert p.t == pytest.approx(7 * 4e-3, abs=1e-15)


def test_saturation_and_nonfinite_force():
    p = SimulatedPlant(BASE)
    p.step(100.0)
    assert p.applied_force_n == BASE.force_limit_n
    p.step(-1e9)
    assert p.applied_force_n == -BASE.force_limit_n
    for bad in (math.nan, math.inf, -math.inf):
        p.step(bad)
        assert p.applied_force_n == 0.0
    assert p.nonfinite_forces == 3

    # a saturated command moves the plant exactly like the limit itself
    a, b = SimulatedPlant(BASE), SimulatedPlant(BASE)
    for _ in range(50):
        a.step(37.0)
        b.step(BASE.force_limit_n)
    assert a.state == b.state
    # NaN behaves exactly like 0
    a, b = SimulatedPlant(BASE, x0=[0, 0.05, 0, 0, 0]), SimulatedPlant(BASE, x0=[0, 0.05, 0, 0, 0])
    for _ in range(50):
        a.step(math.nan)
        b.step(0.0)
    assert a.state == b.state


# ---------------------------------------------------------------------------- friction: Filippov st

# a gap so wide that the carts never touch: each cart is an independent block (travel widened to
# hold the set points)
WIDE = {"c": 10.0}
WIDE_TRAVEL = {"safety": {"travel_min_m": -10.0, "travel_max_m": 10.0}}


def test_block_slides_to_rest_exactly_and_stays():
    cfg = cfg_with(plant=WIDE, **WIDE_TRAVEL)
    p1, p2 = cfg.plant, cfg.plant
    v1, v2 = 0.1, -0.08
    p = SimulatedPlant(cfg, x0=[0.0, v1, 0.0, 0.0, v2])
    q10, _, q20, _ = p.state
    # exact stop times and distances of v(t) = (v0 + Fc/s) e^{-s t/m} - Fc/s
    ts1 = p1.m1 / p1.sigma01 * math.log((v1 + p1.fc1 / p1.sigma01) / (p1.fc1 / p1.sigma01))
    ts2 = p2.m2 / p2.sigma02 * math.log((-v2 + p2.fc2 / p2.sigma02) / (p2.fc2 / p2.sigma02))
    x1s, _ = block_exact(ts1, v1, p1.m1, p1.sigma01, p1.fc1)
    x2s, _ = block_exact(ts2, -v2, p2.m2, p2.sigma02, p2.fc2)

    worst = 0.0
    n = math.ceil(max(ts1, ts2) / p.dt) + 500
    for _ in range(n):
        p.step(0.0)
        t = p.t
        qi, vi, qo, vo = p.state
        e1 = block_exact(min(t, ts1), v1, p1.m1, p1.sigma01, p1.fc1)
        e2 = block_exact(min(t, ts2), -v2, p2.m2, p2.sigma02, p2.fc2)
        worst = max(worst, abs(qi - q10 - e1[0]), abs(-(qo - q20) - e2[0]))
        worst = max(
            worst, abs(vi - (e1[1] if t < ts1 else 0.0)), abs(-vo - (e2[1] if t < ts2 else 0.0))
        )
        if t > ts1:
            assert vi == 0.0  # exactly at rest, no chattering through zero
        if t > ts2:
            assert vo == 0.0
    assert worst < 1e-12
    assert p.state[0] - q10 == pytest.approx(x1s, abs=1e-13)
    assert q20 - p.state[2] == pytest.approx(x2s, abs=1e-13)
    assert p.sticking == (True, True)

    stops = {e.cart: e for e in p.events}
    assert stops[1].kind == stops[2].kind == "stick"
    assert stops[1].t == pytest.approx(ts1, abs=1e-10)
    assert stops[2].t == pytest.approx(ts2, abs=1e-10)
    assert len(p.events) == 2  # one stop per cart, nothing else
    rest = p.state
    run(p, 300)
    assert p.state == rest  # bitwise: a stuck cart does not creep


@pytest.mark.parametrize("substeps", [1, 3, 10])
def test_stop_time_is_located_inside_the_step(substeps):
    cfg = cfg_with(plant=WIDE, **WIDE_TRAVEL, sim={"substeps": substeps})
    pp = cfg.plant
    v0 = 0.05
    ts = pp.m1 / pp.sigma01 * math.log((v0 + pp.fc1 / pp.sigma01) / (pp.fc1 / pp.sigma01))
    p = SimulatedPlant(cfg, x0=[0.0, v0, 0.0, 0.0, 0.0])
    q0 = p.state[0]
    run(p, int(ts / p.dt) + 20)
    (ev,) = [e for e in p.events if e.cart == 1]
    assert ev.kind == "stick" and ev.t == pytest.approx(ts, abs=1e-10)
    assert p.state[0] - q0 == pytest.approx(
        block_exact(ts, v0, pp.m1, pp.sigma01, pp.fc1)[0], abs=1e-11
    )


def test_force_below_coulomb_level_never_moves_a_cart():
    cfg = cfg_with(plant=WIDE, **WIDE_TRAVEL)
    fc1, fc2 = cfg.plant.fc1, cfg.plant.fc2
    p = SimulatedPlant(cfg, x0=[0.0] * 5, disturbance=lambda t: (0.0, -0.999 * fc2))
    start = p.state
    for i in range(1000):
        p.step(fc1 if i % 2 else -0.99 * fc1)  # right up to the limit, both signs
        assert p.state == start
    assert p.sticking == (True, True)
    assert not p.events


def test_force_above_coulomb_level_accelerates_exactly():
    cfg = cfg_with(plant=WIDE, **WIDE_TRAVEL)
    pp = cfg.plant
    f, w = 0.8, 0.5
    p = SimulatedPlant(cfg, x0=[0.0] * 5, disturbance=lambda t: (0.0, w))
    q10, _, q20, _ = p.state
    for _ in range(400):
        p.step(f)
        t = p.t
        # m v' = (F - Fc) - s v from rest
        for (q0, q, v), m, s, fc, force in (
            ((q10, p.state[0], p.state[1]), pp.m1, pp.sigma01, pp.fc1, f),
            ((q20, p.state[2], p.state[3]), pp.m2, pp.sigma02, pp.fc2, w),
        ):
            vinf = (force - fc) / s
            e = math.exp(-s * t / m)
            assert v == pytest.approx(vinf * (1.0 - e), abs=1e-12)
            assert q - q0 == pytest.approx(vinf * (t - m / s * (1.0 - e)), abs=1e-12)
    assert [e.kind for e in p.events] == ["breakaway", "breakaway"]
    assert all(e.t == pytest.approx(0.0, abs=1e-12) for e in p.events)
    assert p.sticking == (False, False)


def test_breakaway_under_a_ramp_and_reverse_slide():
    cfg = cfg_with(plant=WIDE, **WIDE_TRAVEL)
    fc1 = cfg.plant.fc1
    rate = 0.5  # N/s
    p = SimulatedPlant(cfg, x0=[0.0] * 5, disturbance=lambda t: (rate * t, 0.0))
    start = p.state
    run(p, 550)  # 0.55 s: ramp still below fc1
    assert p.state == start
    run(p, 200)
    (ev,) = p.events
    # the disturbance is held per sub-step (midpoint), so breakaway is resolved to one sub-step
    assert ev.kind == "breakaway" and ev.t == pytest.approx(fc1 / rate, abs=p.dt / p.substeps)
    assert p.state[1] > 0.0

    # a sliding cart pushed back hard enough reverses instead of sticking
    q = SimulatedPlant(cfg, x0=[0.0, 0.01, 0.0, 0.0, 0.0])
    run(q, 100, force=-1.0)
    assert q.events[0].kind == "reverse" and q.state[1] < 0.0


def test_stuck_cart_is_pushed_off_through_the_contact():
    """Cart 2 sticks until the spring force reaches Fc2; cart 1 keeps pushing with a constant
    force."""
    cfg = cfg_with(plant={"sigma01": 0.0})
    pp = cfg.plant
    p = SimulatedPlant(cfg, x0=[0.0] * 5)
    qo0 = p.state[2]
    kinds = []
    for _ in range(400):
        p.step(0.5)
        kinds = [(e.cart, e.kind) for e in p.events]
        if (2, "breakaway") not in kinds:
            assert p.state[2] == qo0  # exactly still while stuck
    assert kinds[:3] == [(1, "breakaway"), (0, "engage"), (2, "breakaway")]
    # between engage and breakaway cart 1 (sigma0 = 0) compresses the spring from 0 to Fc2/k:
    # m1 x'' = F - Fc1 - k x, x(0) = 0, x'(0) = v_e, so x = A + B sin(w t) + C cos(w t), A =
    # (F - Fc1)/k
    ev = {(e.cart, e.kind): e.t for e in p.events}
    t_engage = ev[(0, "engage")]
    v_e = math.sqrt(2.0 * (0.5 - pp.fc1) / pp.m1 * (pp.c / 2.0))  # constant acceleration over c/2
    assert t_engage == pytest.approx(v_e / ((0.5 - pp.fc1) / pp.m1), abs=1e-10)
    w = math.sqrt(pp.k / pp.m1)
    amp = (0.5 - pp.fc1) / pp.k
    x_target = pp.fc2 / pp.k

    def x_of(t: float) -> float:
        return amp - amp * math.cos(w * t) + v_e / w * math.sin(w * t)

    lo, hi = 0.0, math.pi / w
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if x_of(mid) < x_target else (lo, mid)
    assert ev[(2, "breakaway")] - t_engage == pytest.approx(lo, abs=1e-9)


def test_preloaded_contact_sticks_each_cart_independently():
    """Carts at rest with a compressed spring: each sticks while the spring force is within its
    Fc."""
    pp = BASE.plant
    # T = 0.16 N: below both Coulomb levels (0.3, 0.2): nothing moves, ever
    p = SimulatedPlant(BASE, x0=[pp.c / 2 + 0.16 / pp.k, 0.0, 0.0, 0.0, 0.0])
    start = p.state
    run(p, 300)
    assert p.state == start and p.sticking == (True, True)
    assert p.transmitted_force_n == pytest.approx(0.16, rel=1e-9)
    # T = 0.25 N: cart 2 (Fc2 = 0.2) is pushed off, cart 1 (Fc1 = 0.3) holds; cart 2 then
    # sticks again
    p = SimulatedPlant(BASE, x0=[pp.c / 2 + 0.25 / pp.k, 0.0, 0.0, 0.0, 0.0])
    qi0, _, qo0, _ = p.state
    for _ in range(500):
        p.step(0.0)
        assert p.state[0] == qi0 and p.state[1] == 0.0
    assert [(e.cart, e.kind) for e in p.events][:2] == [(2, "breakaway"), (2, "stick")]
    assert p.state[2] > qo0 and p.sticking == (True, True)
    assert abs(p.transmitted_force_n) <= pp.fc2


# ---------------------------------------------------------------------------- backlash contact


def test_free_oscillation_through_contact_conserves_energy_and_momentum():
    cfg = cfg_with(plant=FRICTIONLESS)
    pp = cfg.plant
    v0 = 0.1
    p = SimulatedPlant(cfg, x0=[0.0, v0, 0.0, 0.0, 0.0])  # d = 0: centre of the gap
    e0 = p.mechanical_energy()
    mom0 = pp.m1 * v0
    worst_e = worst_p = 0.0
    for _ in range(5000):
        p.step(0.0)
        worst_e = max(worst_e, abs(p.mechanical_energy() - e0) / e0)
        worst_p = max(worst_p, abs(pp.m1 * p.state[1] + pp.m2 * p.state[3] - mom0))
    assert worst_e < 1e-12
    assert worst_p < 1e-14

    # closed form: the relative motion flies across the gap at |v_rel| = v0 and spends a
    # half-period pi sqrt(mu/k) in contact; event times follow exactly.
    mu = pp.m1 * pp.m2 / (pp.m1 + pp.m2)
    t_contact = math.pi * math.sqrt(mu / pp.k)
    t_flight = pp.c / v0
    evs = list(p.events)
    assert len(evs) > 40
    t = 0.5 * pp.c / v0
    for i, ev in enumerate(evs):
        assert ev.cart == 0 and ev.kind == ("engage" if i % 2 == 0 else "release")
        assert ev.t == pytest.approx(t, abs=1e-10)
        t += t_contact if i % 2 == 0 else t_flight


def test_engaged_linear_motion_matches_matrix_exponential():
    """Permanently engaged (large offset), viscous only: the plant is linear, compare with expm."""
    cfg = cfg_with(plant={"fc1": 0.0, "fc2": 0.0})
    pp = cfg.plant
    force = 5.0  # pushes cart 2 through the spring; the compression stays near F m2 / (m1 + m2) / k
    x0 = [0.01, 0.05, 0.0, 0.0, 0.04]  # d - c/2 = 5 mm, small relative velocity
    p = SimulatedPlant(cfg, x0=x0)
    m1, m2, k, s1, s2, half = pp.m1, pp.m2, pp.k, pp.sigma01, pp.sigma02, pp.c / 2
    # state (qi, vi, qo, vo); T = k (qi - qo + off - half)
    off = pp.ab + pp.c / 2
    a = np.array(
        [
            [0, 1, 0, 0],
            [-k / m1, -s1 / m1, k / m1, 0],
            [0, 0, 0, 1],
            [k / m2, 0, -k / m2, -s2 / m2],
        ],
        dtype=float,
    )
    b = np.array([0.0, (force - k * (off - half)) / m1, 0.0, k * (off - half) / m2])
    aug = np.zeros((5, 5))
    aug[:4, :4] = a
    aug[:4, 4] = b
    y0 = np.array([*p.state, 1.0])
    worst = 0.0
    for n in range(1, 1001):
        p.step(force)
        if n % 50 == 0:
            exact = expm(aug * n * p.dt) @ y0
            worst = max(worst, float(np.max(np.abs(np.array(p.state) - exact[:4]))))
            assert p.state[0] - p.state[2] + off > half
    assert worst < 1e-12
    assert not p.events


def test_deadzone_transmitted_force():
    p = SimulatedPlant(BASE, x0=[0.02, 0.0, 0.0, 0.0, 0.0])
    pp = BASE.plant
    for f in (0.0, 1.0, -3.0):
        p.step(f)
        qi, _, qo, _ = p.state
        d = qi - qo + pp.ab + pp.c / 2
        assert p.transmitted_force_n == pytest.approx(
            model.deadzone_force(d, pp.k, pp.c), rel=1e-12
        )
    assert p.transmitted_force_n != 0.0


@pytest.mark.parametrize("shape", ["matched", "paper"])
@pytest.mark.parametrize("with_disturbance", [False, True])
def test_smooth_backlash_force_and_trajectory(shape, with_disturbance):
    cfg = BASE.with_overrides(
        {
            "simulation": {"backlash_model": "smooth"},
            "plant": {"fc1": 0.0, "fc2": 0.0},
            "design": {"smooth_backlash": shape},
        }
    )
    pp = cfg.plant
    hs = model.smooth_eta_scale(pp.c, shape)
    off = pp.ab + pp.c / 2
    amp = 0.2 if with_disturbance else 0.0
    p = SimulatedPlant(
        cfg, x0=[0.0, 0.15, 0.0, 0.0, 0.0], disturbance=lambda t: (amp * math.sin(10 * t), 0.0)
    )

    def rhs(t, y):
        qi, vi, qo, vo = y
        tr = model.smooth_force(qi - qo + off, pp.k, hs)
        return [
            vi,
            (0.3 - tr - pp.sigma01 * vi + amp * math.sin(10 * t)) / pp.m1,
            vo,
            (tr - pp.sigma02 * vo) / pp.m2,
        ]

    n = 1000
    ts = [(i + 1) * p.dt for i in range(n)]
    ref = solve_ivp(
        rhs, (0.0, ts[-1]), list(p.state), method="DOP853", t_eval=ts, rtol=1e-13, atol=1e-15
    )
    worst = 0.0
    for i in range(n):
        p.step(0.3)
        qi, _, qo, _ = p.state
        assert p.transmitted_force_n == model.smooth_force(qi - qo + off, pp.k, hs)
        worst = max(worst, max(abs(a - b) for a, b in zip(p.state, ref.y[:, i])))
    # RK4 itself is at round-off; the disturbance held at sub-step midpoints costs O(h^2)
    # (~5e-9 m here)
    assert worst < (1e-8 if with_disturbance else 1e-12)


# ---------------------------------------------------------------------------- Dahl friction


def test_dahl_approaches_coulomb_for_large_stiffness():
    pp = BASE.plant
    v0 = 0.05
    ts = pp.m1 / pp.sigma01 * math.log((v0 + pp.fc1 / pp.sigma01) / (pp.fc1 / pp.sigma01))
    xs, _ = block_exact(ts, v0, pp.m1, pp.sigma01, pp.fc1)
    errors = []
    for sigma1 in (1e3, 1e4, 1e5):
        cfg = cfg_with(
            plant=WIDE,
            **WIDE_TRAVEL,
            sim={"friction_model": "dahl", "dahl_sigma1": [sigma1, sigma1]},
        )
        p = SimulatedPlant(cfg, x0=[0.0, v0, 0.0, 0.0, 0.0])
        q0 = p.state[0]
        run(p, int(ts / p.dt) + 300)
        errors.append(abs(p.state[0] - q0 - xs))
        fd1, _ = p.dahl_state
        assert abs(fd1) <= pp.fc1 * (1 + 1e-12)
        assert p.event_overflows == 0
    # the Dahl stop position converges to the Coulomb one, roughly like Fc / sigma1
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 5 * pp.fc1 / 1e5


def test_dahl_presliding_matches_a_stiff_ode_solution():
    """Below Fc the Dahl model only pre-slides (it creeps a little: a known Dahl property, eq 10 as
    written)."""
    sigma1 = 1e5
    cfg = cfg_with(
        plant=WIDE, **WIDE_TRAVEL, sim={"friction_model": "dahl", "dahl_sigma1": [sigma1, sigma1]}
    )
    pp = cfg.plant
    f = 0.5 * pp.fc1
    p = SimulatedPlant(cfg, x0=[0.0] * 5)
    q0 = p.state[0]

    def rhs(t, y):
        _q, v, fd = y
        return [v, (f - pp.sigma01 * v - fd) / pp.m1, model.dahl_rate(fd, v, sigma1, pp.fc1)]

    n = 100
    ts = [(i + 1) * p.dt for i in range(n)]
    ref = solve_ivp(
        rhs,
        (0, ts[-1]),
        [0.0, 0.0, 0.0],
        method="Radau",
        t_eval=ts,
        rtol=1e-11,
        atol=[1e-15, 1e-13, 1e-12],
    )
    for i in range(n):
        p.step(f)
        assert p.state[0] - q0 == pytest.approx(ref.y[0, i], abs=1e-12)
        assert p.state[1] == pytest.approx(ref.y[1, i], abs=1e-10)
        assert p.dahl_state[0] == pytest.approx(ref.y[2, i], abs=1e-8)
    assert sum(e.kind == "dahl_reversal" for e in p.events) >= 4
    assert abs(p.state[0] - q0) < 5 * pp.fc1 / sigma1  # micrometres: no gross sliding


def test_dahl_constant_force_steady_velocity_matches_coulomb():
    cfg = cfg_with(
        plant=WIDE, **WIDE_TRAVEL, sim={"friction_model": "dahl"}
    )  # default sigma1 = 2000 N/m
    pp = cfg.plant
    p = SimulatedPlant(cfg, x0=[0.0] * 5)
    run(p, 3000, force=0.8)
    # sliding steadily, the Dahl force is exactly Fc and the velocity that of the Coulomb law
    # (up to the fading effect of the pre-sliding build-up at the start)
    e = math.exp(-pp.sigma01 * p.t / pp.m1)
    assert p.state[1] == pytest.approx((0.8 - pp.fc1) / pp.sigma01 * (1 - e), abs=1e-4)
    assert p.dahl_state[0] == pytest.approx(pp.fc1, rel=1e-12)


# ---------------------------------------------------------------------------- general path = fast p


@pytest.mark.parametrize("with_disturbance", [False, True])
def test_general_integrator_agrees_with_the_fast_linear_path(with_disturbance):
    """The RK4 used for smooth/Dahl models reproduces the inlined dead-zone + Coulomb path."""
    x0 = [-0.03, 0.0, 0.0, -0.02, 0.0]
    w = (lambda t: (0.2 * math.sin(10 * t), 0.1 * math.cos(7 * t))) if with_disturbance else None
    fast = SimulatedPlant(BASE, x0=x0, disturbance=w)
    slow = SimulatedPlant(BASE, x0=x0, disturbance=w)
    slow._fast = False  # the generic sub-step loop ...
    slow._rk4 = slow._rk4_general  # type: ignore[method-assign]  # ... with the general RK4
    for i in range(1500):
        x1, x2, x4, x5 = fast.error_state()
        u = -20.0 * x4 - 5.0 * x5 - 10.0 * x1 - 2.0 * x2 + (1.0 if i < 300 else 0.0)
        fast.step(u)
        slow.step(u)
    assert fast.event_count > 5
    assert [(e.cart, e.kind) for e in fast.events] == [(e.cart, e.kind) for e in slow.events]
    assert max(abs(a - b) for a, b in zip(fast.state, slow.state)) < 1e-12


@pytest.mark.parametrize(
    "overrides", [{}, {"backlash_model": "smooth"}, {"friction_model": "dahl"}]
)
def test_closed_loop_trajectory_is_converged_in_the_substep_count(overrides):
    """Stick-slip, contact and feedback together: 5 and 20 sub-steps give the same trajectory."""
    runs = []
    for substeps in (5, 20):
        p = SimulatedPlant(cfg_with(sim={"substeps": substeps, **overrides}))
        traj = []
        for _ in range(1500):
            x1, x2, x4, x5 = p.error_state()
            p.step(-30.0 * x4 - 4.0 * x5 - 10.0 * x1 - 1.0 * x2)
            traj.append(p.state)
        runs.append((np.array(traj), [(e.cart, e.kind) for e in p.events]))
    (a, ev_a), (b, ev_b) = runs
    assert len(ev_a) > 3 and ev_a == ev_b
    assert np.max(np.abs(a - b)) < 1e-11


# ---------------------------------------------------------------------------- energy bound (propert


@settings(max_examples=40, deadline=None)
@given(
    x1=st.floats(-0.03, 0.03),
    x2=st.floats(-0.3, 0.3),
    x4=st.floats(-0.03, 0.03),
    x5=st.floats(-0.3, 0.3),
    friction=st.sampled_from(["none", "viscous", "coulomb"]),
    backlash=st.sampled_from(["deadzone", "smooth"]),
)
def test_energy_never_increases_without_input(x1, x2, x4, x5, friction, backlash):
    plant = {"none": FRICTIONLESS, "viscous": {"fc1": 0.0, "fc2": 0.0}, "coulomb": {}}[friction]
    cfg = cfg_with(plant=plant or None, sim={"backlash_model": backlash})
    p = SimulatedPlant(cfg, x0=[x1, x2, 0.0, x4, x5])
    e_prev = e0 = p.mechanical_energy()
    for _ in range(150):
        p.step(0.0)
        e = p.mechanical_energy()
        if friction == "none":
            # conservative: RK4 is not symplectic, but its drift is at round-off at this step size
            assert e == pytest.approx(e0, rel=1e-10, abs=1e-15)
        else:
            assert e <= e_prev + 1e-12 * e0 + 1e-18
        e_prev = e
    assert p.event_overflows == 0


# ---------------------------------------------------------------------------- encoder and disturban


def test_quantization_to_counts():
    cpm = BASE.encoder.counts_per_m
    p = SimulatedPlant(BASE, x0=[0.0, 0.037, 0.0, 0.0, -0.011])
    for _ in range(30):
        p.step(0.0)
        c1, c2 = p.encoder_counts()
        assert isinstance(c1, int) and isinstance(c2, int)
        qi, _, qo, _ = p.state
        assert (c1, c2) == (round(qi * cpm), round(qo * cpm))
        assert p.measure() == (c1 / cpm, c2 / cpm)
        assert abs(p.measure()[0] - qi) <= 0.5 / cpm + 1e-15
        assert p.sample_time == p.t


def test_noise_is_seeded_and_reads_do_not_redraw():
    cfg = cfg_with(sim={"noise_std_m": 2e-5, "noise_seed": 7})
    cpm = cfg.encoder.counts_per_m

    def record(c):
        p = SimulatedPlant(c, x0=[0.0] * 5)
        out = []
        for _ in range(3000):
            p.step(0.0)
            first = p.encoder_counts()
            assert p.encoder_counts() == first and p.measure() == (first[0] / cpm, first[1] / cpm)
            out.append(first)
        return p, np.array(out, dtype=float)

    p, a = record(cfg)
    _, b = record(cfg)
    _, c = record(cfg.with_overrides({"simulation": {"noise_seed": 8}}))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    qi, _, qo, _ = p.state  # at rest throughout
    err = a / cpm - np.array([qi, qo])
    expected = math.sqrt(2e-5**2 + 1.0 / (12 * cpm**2))
    assert err.std(axis=0) == pytest.approx([expected, expected], rel=0.06)
    assert abs(err.mean()) < 3 * expected / math.sqrt(a.size)


def test_disturbance_is_applied_at_substep_midpoints():
    cfg = cfg_with(plant=WIDE, **WIDE_TRAVEL)
    pp = cfg.plant
    calls: list[float] = []

    def w(t: float) -> tuple[float, float]:
        calls.append(t)
        return (0.0, 1.0)

    p = SimulatedPlant(cfg, x0=[0.0] * 5, disturbance=w)
    qo0 = p.state[2]
    run(p, 200)
    h = p.dt / p.substeps
    assert len(calls) == 200 * p.substeps
    assert calls[:3] == pytest.approx([0.5 * h, 1.5 * h, 2.5 * h], abs=1e-15)
    assert p.state[0] == SimulatedPlant(cfg, x0=[0.0] * 5).state[0]  # cart 1 untouched
    t = p.t
    vinf = (1.0 - pp.fc2) / pp.sigma02
    e = math.exp(-pp.sigma02 * t / pp.m2)
    assert p.state[3] == pytest.approx(vinf * (1 - e), abs=1e-12)
    assert p.state[2] - qo0 == pytest.approx(vinf * (t - pp.m2 / pp.sigma02 * (1 - e)), abs=1e-12)


def test_events_are_plant_events():
    p = SimulatedPlant(BASE)
    run(p, 500, force=2.0)
    assert p.event_count == len(p.events) > 0
    assert all(isinstance(e, PlantEvent) and e.cart in (0, 1, 2) for e in p.events)
    assert all(a.t <= b.t for a, b in zip(p.events, list(p.events)[1:]))
