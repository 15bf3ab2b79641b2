"""Strict closed-loop metrics of one run, for sweeps over a population of rigs.

All on cart 2's error ``x4 = qo - qdo`` (m) of the true simulated state and the applied force
(N), sampled once per control period:

- ``settling_time_s``: the last entry into the band ``|x4| <= band_m``, judged over the whole run
  (a run that leaves the band again later has not settled then); None if the run ends outside.
- ``band_margin_m``: how far inside the band the error stays at the end: ``band_m - max |x4|``
  over the last ``tail_s`` seconds (negative when it ends outside).
- ``overshoot_m``: the largest excursion past the set point, on the side opposite the initial
  error (0 if it never crosses).
- ``peak_force_n``, ``iae_m_s`` (integral of ``|x4|``), ``rms_after_settling_m`` (RMS of ``x4``
  from the settling time on; None if never settled).
- ``residual_p2p_m``: peak-to-peak of ``x4`` over the last ``tail_s`` seconds (still moving?).
- ``stalled``: the run ends outside the band with cart 2 at rest there (peak-to-peak over the
  tail below ``STILL_P2P_M``): stuck in stick-slip, not converging.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

DEFAULT_BAND_M = 5e-4  # the paper's settling band, 0.5 mm
DEFAULT_TAIL_S = 5.0
STILL_P2P_M = 1e-6  # under a micrometre of motion over the tail: at rest


@dataclass(frozen=True)
class RunMetrics:
    """The metrics of one closed-loop run (module docstring); SI units."""

    settling_time_s: float | None
    band_margin_m: float
    overshoot_m: float
    peak_force_n: float
    iae_m_s: float
    rms_after_settling_m: float | None
    residual_p2p_m: float
    stalled: bool
    final_error_m: float

    def as_dict(self) -> dict[str, float | bool | None]:
        """The metrics by name."""
        return asdict(self)


def run_metrics(
    t: np.ndarray,
    x4: np.ndarray,
    force: np.ndarray,
    *,
    band_m: float = DEFAULT_BAND_M,
    tail_s: float = DEFAULT_TAIL_S,
) -> RunMetrics:
    """The metrics of a run sampled at ``t`` (s, evenly spaced, from 0) with cart-2 error ``x4``
    (m) and applied ``force`` (N)."""
    t, x4, force = (np.asarray(a, dtype=float) for a in (t, x4, force))
    if not (t.ndim == x4.ndim == force.ndim == 1 and t.size == x4.size == force.size > 1):
        raise ValueError("t, x4 and force must be 1-D arrays of the same length (> 1)")
    if not band_m > 0 or not tail_s > 0:
        raise ValueError(f"band_m and tail_s must be > 0, got {band_m!r}, {tail_s!r}")
    dt = float(t[1] - t[0])
    err = np.abs(x4)
    outside = np.flatnonzero(err > band_m)
    if outside.size == 0:
        settle_i: int | None = 0
    elif outside[-1] + 1 < t.size:
        settle_i = int(outside[-1]) + 1
    else:
        settle_i = None
    if settle_i is None:
        settling, rms = None, None
    else:
        settled = x4[settle_i:]
        settling = float(t[settle_i])
        rms = float(np.sqrt(np.mean(settled * settled)))
    side = np.sign(x4[0])
    overshoot = float(max(0.0, np.max(-side * x4))) if side != 0 else float(np.max(err))
    tail = x4[t >= t[-1] - tail_s + 0.5 * dt]
    p2p = float(np.ptp(tail)) if tail.size else 0.0
    margin = band_m - float(np.max(np.abs(tail))) if tail.size else band_m - float(err[-1])
    return RunMetrics(
        settling_time_s=settling,
        band_margin_m=margin,
        overshoot_m=overshoot,
        peak_force_n=float(np.max(np.abs(force))),
        iae_m_s=float(np.sum(err) * dt),
        rms_after_settling_m=rms,
        residual_p2p_m=p2p,
        stalled=settle_i is None and p2p < STILL_P2P_M,
        final_error_m=float(err[-1]),
    )
