"""How well a controller makes cart 2 follow a reference trajectory, in simulation (the figures of
``ecp-rt report``'s tracking section).

A run starts at rest on the set points (x0 = 0), so the figures are the reference's alone; it lasts
the soft start, the trajectory and 2 s more. Errors are the true cart 2 position (not the
encoder's) against the set point the controller regulated to.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ecp_rt.config import RigConfig
from ecp_rt.control.registry import make_controller
from ecp_rt.control.trajectory import Trajectory, parse_reference
from ecp_rt.plant.scenarios import SCENARIOS
from ecp_rt.studies.scenarios import run_closed_loop

# The report's references: ECP-style steps of 10 mm with 3 s dwells (shaped over 0.3 s), and a
# 0.5 Hz sinusoid of 5 mm amplitude.
TRACKING_REFERENCES = {
    "step sequence": "step:size_m=0.01,dwell_s=3,reps=2,rise_s=0.3",
    "0.5 Hz sinusoid": "sine:amplitude_m=0.005,freq_hz=0.5,cycles=5",
}
TRACKING_CONTROLLERS = ("hinf", "hinf-nominal", "pid")
STEP_BAND_M = 0.5e-3  # a step is reached when cart 2 is this close at the end of its dwell
MAX_LAG_S = 0.5
AFTER_S = 2.0  # simulated after the trajectory's end


def lag_s(position: np.ndarray, reference: np.ndarray, rate_hz: float) -> float:
    """The delay (s, 0 to ``MAX_LAG_S``) at which ``position`` best matches ``reference``
    (both offsets from the same point, sampled at ``rate_hz``): the peak of their normalized
    cross-correlation over the overlap of each shift."""
    n = position.size

    def match(k: int) -> float:
        a, b = position[k:], reference[: n - k]
        norm = float(np.linalg.norm(a) * np.linalg.norm(b))
        return float(np.dot(a, b)) / norm if norm > 0.0 else 0.0

    best = max(range(min(n - 1, round(MAX_LAG_S * rate_hz)) + 1), key=match)
    return best / rate_hz


def _steps_reached(
    trajectory: Trajectory, t: np.ndarray, error: np.ndarray, start_s: float
) -> tuple[int, int]:
    """Of a step trajectory's moves, how many end (at the end of their dwell) within the band."""
    dwell = float(trajectory.params["dwell_s"])
    ends = [start_s + dwell * (i + 1) for i in range(2 * int(trajectory.params["reps"]))]
    reached = sum(
        1 for e in ends if abs(error[max(0, int(np.searchsorted(t, e)) - 1)]) <= STEP_BAND_M
    )
    return reached, len(ends)


def tracking_metrics(cfg: RigConfig, controller: str, trajectory: Trajectory) -> dict:
    """Simulate ``controller`` following ``trajectory`` on the rig ``cfg`` and measure it: the
    RMS and largest error over the trajectory, the lag, the peak force and, for steps, how many
    were reached."""
    at_rest = cfg.with_overrides({"initial": {"x0": [0.0] * 5}}, "at rest on the set points")
    ctl = make_controller(controller, at_rest)
    ctl.set_reference(trajectory)
    start = at_rest.controller.setpoint_ramp_s if controller.startswith("hinf") else 0.0
    trace = run_closed_loop(
        at_rest, ctl, SCENARIOS["unperturbed"], start + trajectory.duration_s + AFTER_S
    )
    t = trace.t
    span = (t >= start) & (t < start + trajectory.duration_s)
    cart2 = trace.x[:, 2]  # offset from qdo
    ref = trace.ref[:, 1] - at_rest.qdo
    error = cart2 - ref
    out: dict[str, Any] = {
        "rms_error_m": float(np.sqrt(np.mean(error[span] ** 2))),
        "max_error_m": float(np.max(np.abs(error[span]))),
        "lag_s": lag_s(cart2[span], ref[span], ctl.rate_hz),
        "peak_force_n": float(np.max(np.abs(trace.tau))),
        "final_error_m": float(abs(error[-1])),
        "steps_reached": None,
    }
    if trajectory.kind == "step":
        out["steps_reached"] = list(_steps_reached(trajectory, t, error, start))
    return out


def tracking_table(cfg: RigConfig) -> list[dict]:
    """The report's tracking figures: every reference of ``TRACKING_REFERENCES`` under every
    controller of ``TRACKING_CONTROLLERS``."""
    rows = []
    for label, spec in TRACKING_REFERENCES.items():
        trajectory = parse_reference(spec)
        for controller in TRACKING_CONTROLLERS:
            m = tracking_metrics(cfg, controller, trajectory)
            rows.append({"reference": label, "spec": spec, "controller": controller, **m})
    return rows


__all__ = [
    "TRACKING_CONTROLLERS",
    "TRACKING_REFERENCES",
    "lag_s",
    "tracking_metrics",
    "tracking_table",
]
