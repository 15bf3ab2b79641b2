"""The paper's experiments in simulation: closed-loop runs of a controller on the simulated plant
under a scenario (:mod:`ecp_rt.plant.scenarios`), and their metrics."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ecp_rt.config import RigConfig
from ecp_rt.control.controllers import Controller
from ecp_rt.design.model import smooth_eta_scale, smooth_force
from ecp_rt.errors import UsageError
from ecp_rt.plant.scenarios import SCENARIOS, Scenario
from ecp_rt.plant.simulated import SimulatedPlant

SETTLING_BAND_M = 5e-4  # |x4| band of the settling time (0.5 mm)
RMS_FROM_S = 5.0  # rms_error_m is taken over t >= 5 s


@dataclass
class Trace:
    """Sampled closed-loop signals, one row per control period (arrays of equal length)."""

    t: np.ndarray  # s
    x: np.ndarray  # (n, 4) true x1, x2, x4, x5
    y: np.ndarray  # (n, 2) measured positions qi, qo (m)
    xi: np.ndarray  # (n, 5) filter state
    tau_cmd: np.ndarray  # N
    tau: np.ndarray  # N, saturated
    tau_d: np.ndarray  # N
    u: np.ndarray  # N
    transmitted: np.ndarray  # N, dead-zone force T of the plant
    transmitted_smooth: np.ndarray  # N, the smooth model's T at the same deflection (paper Fig. 5)
    ref: np.ndarray  # (n, 2) set points of cart 1 and cart 2 the controller regulated to (m)


def run_closed_loop(
    cfg: RigConfig, controller: Controller, scenario: Scenario, duration_s: float
) -> Trace:
    """Simulate the plant under ``controller`` for ``duration_s`` at the controller's rate (its
    forces divided by ``plant.force_scale`` on the way to the plant, as the HAL does)."""
    if not duration_s > 0:
        raise UsageError(f"duration must be > 0 s, got {duration_s}")
    plant = SimulatedPlant(cfg, disturbance=scenario.disturbance, rate_hz=controller.rate_hz)
    controller.reset()
    n = round(duration_s * controller.rate_hz)
    qdi, qdo = cfg.qdi, cfg.qdo
    rows = []
    out = []
    step, measure = controller.step, plant.measure
    scale = cfg.plant.force_scale
    for _ in range(n):
        t = plant.t
        qi, vi, qo, vo = plant.state
        y1, y2 = measure()
        o = step(y1, y2)
        rows.append((t, qi - qdi, vi, qo - qdo, vo, y1, y2, plant.transmitted_force_n))
        out.append(o)
        plant.step(o.tau / scale)
    r = np.array(rows).reshape(-1, 8)
    xi = np.array([o.xi for o in out]).reshape(-1, 5)
    f = np.array([(o.tau_cmd, o.tau, o.tau_d, o.u) for o in out]).reshape(-1, 4)
    ref = np.array([o.ref for o in out], dtype=float).reshape(-1, 2)
    # the smooth law's force at the same deflection d = x1 - x4, for Fig. 5 (off the
    # simulation loop)
    p = cfg.plant
    h = smooth_eta_scale(p.c, cfg.design.smooth_backlash)
    smooth = np.array([smooth_force(d, p.k, h) for d in r[:, 1] - r[:, 3]])
    return Trace(
        r[:, 0], r[:, 1:5], r[:, 5:7], xi, f[:, 0], f[:, 1], f[:, 2], f[:, 3], r[:, 7], smooth, ref
    )


def settling_time(t: np.ndarray, err: np.ndarray, band: float = SETTLING_BAND_M) -> float | None:
    """First time after which ``|err|`` stays within ``band`` to the end; None if it never
    settles."""
    outside = np.nonzero(np.abs(err) > band)[0]
    if outside.size == 0:
        return float(t[0])
    last = int(outside[-1])
    return None if last + 1 >= t.size else float(t[last + 1])


def metrics(trace: Trace) -> dict:
    """The metrics of a run (docs/design.md section 9; x4 is the cart-2 error)."""
    t, x4 = trace.t, trace.x[:, 2]
    dt = float(t[1] - t[0]) if t.size > 1 else 0.0
    late = t >= RMS_FROM_S
    return {
        "settling_time_s": settling_time(t, x4),
        "final_error_m": float(abs(x4[-1])),
        "peak_force_n": float(np.max(np.abs(trace.tau))),
        "iae_m_s": float(np.sum(np.abs(x4)) * dt),
        "rms_error_m": float(np.sqrt(np.mean(x4[late] ** 2))) if late.any() else None,
        "duration_s": float(t[-1] + dt),
    }


def simulate(
    plant_cfg: RigConfig,
    controller: Controller,
    scenario: str,
    duration_s: float,
    believed_force_scale: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The closed loop, lean (for sweeps and tuning): ``(t, x4, force)`` per control period, with
    ``x4`` the true cart-2 error of the rig ``plant_cfg`` and ``controller`` built from whatever
    configuration it believes. Forces go to the plant divided by the ``plant.force_scale`` the
    controller's configuration believes, as the HAL does (default: the rig's own)."""
    plant = SimulatedPlant(
        plant_cfg, disturbance=SCENARIOS[scenario].disturbance, rate_hz=controller.rate_hz
    )
    controller.reset()
    n = round(duration_s * controller.rate_hz)
    qdo = plant_cfg.qdo
    x4 = np.empty(n)
    force = np.empty(n)
    step, measure, advance = controller.step, plant.measure, plant.step
    scale = plant_cfg.plant.force_scale if believed_force_scale is None else believed_force_scale
    for i in range(n):
        x4[i] = plant.state[2] - qdo
        tau = step(*measure()).tau
        force[i] = tau
        advance(tau / scale)
    return np.arange(n) / controller.rate_hz, x4, force
