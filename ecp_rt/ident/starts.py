"""Starting values for the fit, by closed forms on the logs, so that a bad guess cannot send the
fit astray; what no closed form gives starts at the logged configuration's (nominal) value.

* ``fc1``: the force at which cart 1 first moves in the break-away ramps (mean of the ramps).
* ``c``, ``ab``: the contact edges found by the gap traverses. A traverse stops when cart 2 has
  moved; the deflection ``y1 - y2`` when cart 2 first moved is ``-ab + delta`` at the upper edge and
  ``-ab - c - delta`` at the lower one, ``delta = fc2 / k`` the spring's deflection at break-away.
* ``m1 / force_scale``: a regression of the chirp's command on cart 1's acceleration, velocity and
  the sign of its velocity; the chirp with an added mass gives ``(m1 + dm) / force_scale``, and the
  two give ``force_scale`` and ``m1``.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from scipy.signal import savgol_filter

from ecp_rt.ident.logs import ExperimentLog

_MOVED_COUNTS = 2.5  # a cart that moved more than this from its rest has broken away
_LEFT_EDGE_M = 2e-3  # a traverse meets the far edge only after cart 1 has gone this far


def _moves(log: ExperimentLog, kind_index: list[int]) -> list[np.ndarray]:
    """Sample indices of each listed move of the log (by the move index logged in xi[2])."""
    return [np.nonzero(log.move == i)[0] for i in kind_index]


def _experiment_moves(
    logs: list[ExperimentLog], experiment: str, kind: str
) -> Iterator[tuple[ExperimentLog, float, np.ndarray]]:
    """``(log, one encoder count in m, sample indices)`` of every move of ``kind`` (two samples
    or more) in the logs of ``experiment``."""
    for log in logs:
        if log.experiment != experiment:
            continue
        count = 1.0 / log.config.encoder.counts_per_m
        for at in _moves(log, log.move_indices(kind)):
            if at.size >= 2:
                yield log, count, at


def breakaway_fc1(logs: list[ExperimentLog]) -> float | None:
    """Cart 1's Coulomb level from the break-away ramps (N, as commanded times no scale)."""
    onsets = []
    for log, count, at in _experiment_moves(logs, "breakaway", "BreakAway"):
        moved = np.nonzero(np.abs(log.q[at, 0] - log.q[at[0], 0]) > _MOVED_COUNTS * count)[0]
        if moved.size and at[moved[0]] > 0:
            onsets.append(abs(float(log.command[at[moved[0]] - 1])))
    return float(np.median(onsets)) if onsets else None


def gap_edges(logs: list[ExperimentLog], delta_m: float) -> tuple[float, float] | None:
    """``(c, ab)`` from the gap traverses, or None without them."""
    upper: list[float] = []
    lower: list[float] = []
    for log, count, at in _experiment_moves(logs, "gap", "Track"):
        q = log.q[at]
        way = np.sign(q[-1, 0] - q[0, 0])  # the traverse's direction
        # the contact: cart 2 pushed the traverse's way once cart 1 has left the edge it
        # started from (not cart 2 settling from the last traverse)
        pushed = (q[:, 1] - q[0, 1]) * way > _MOVED_COUNTS * count
        away = np.abs(q[:, 0] - q[0, 0]) > _LEFT_EDGE_M
        moved = np.nonzero(pushed & away)[0]
        if not moved.size or way == 0.0:
            continue
        i = moved[0]
        d = float(q[i, 0] - q[i, 1])
        (upper if way > 0 else lower).append(d)
    if not (upper and lower):
        return None
    up, low = float(np.median(upper)), float(np.median(lower))
    ab = -(up - delta_m)
    c = up - low - 2.0 * delta_m
    return c, ab


def chirp_inertia(log: ExperimentLog) -> float | None:
    """``(m1 + added mass) / force_scale`` from a chirp log by regression (kg per unit scale)."""
    dt = 1.0 / log.rate_hz
    at = np.concatenate(_moves(log, log.move_indices("Chirp")))
    if at.size < 200:
        return None
    y = log.q[:, 0]
    v = savgol_filter(y, 31, 3, deriv=1, delta=dt)
    a = savgol_filter(y, 31, 3, deriv=2, delta=dt)
    keep = at[(at > 40) & (at < y.size - 40)]
    # the command of sample k acts over the period after it: compare with the motion then
    X = np.column_stack([a[keep + 1], v[keep + 1], np.sign(v[keep + 1])])
    coef, *_ = np.linalg.lstsq(X, log.command[keep], rcond=None)
    m = float(coef[0])
    return m if m > 0 else None


def starting_values(logs: list[ExperimentLog]) -> dict[str, float]:
    """The fit's start: closed forms where the logs allow (module docstring), else the logged
    configuration's values."""
    plant = logs[0].config.plant
    start = {
        "m1": plant.m1,
        "m2": plant.m2,
        "sigma01": plant.sigma01,
        "sigma02": plant.sigma02,
        "fc1": plant.fc1,
        "fc2": plant.fc2,
        "k": plant.k,
        "c": plant.c,
        "ab": plant.ab,
        "force_scale": 1.0,
    }
    inertia: dict[float, float] = {}
    for log in logs:
        if log.experiment == "chirp":
            m = chirp_inertia(log)
            if m is not None:
                inertia.setdefault(log.added_mass_kg, m)
    if len(inertia) >= 2:
        (dm0, m0), (dm1, m1) = sorted(inertia.items())[:2]
        scale = (dm1 - dm0) / (m1 - m0) if m1 > m0 else None
        if scale is not None and 0.2 < scale < 5.0:
            start["force_scale"] = scale
            start["m1"] = scale * m0 - dm0
    fc1 = breakaway_fc1(logs)
    if fc1 is not None:
        start["fc1"] = fc1 * start["force_scale"]
    edges = gap_edges(logs, plant.fc2 / plant.k)
    if edges is not None and edges[0] > 0:
        start["c"], start["ab"] = edges  # ab of either sign: the fit refuses one beyond its range
    return start
