"""Replay a run log: re-run the filter and controller on the logged measurements, offline.

With the log's own configuration, the controller is rebuilt from the logged ``config`` and
``design`` metadata (the design model is recomputed from the config and checked against the
logged matrices; P, Z and gamma are taken from the log, so no Riccati solver runs, and the
filter steps on the logged discretization, so no matrix exponential is recomputed) through the
same :func:`ecp_rt.log.runlog.build_controller` the daemon used. Positions come from the logged
encoder counts through :class:`ecp_rt.hal.board.Units` exactly as in the loop, and the step is plain
IEEE float arithmetic, so the replayed forces equal the logged ones bit for bit on any machine
(with the smooth backlash law in the filter, only where the C library computes tanh alike).
With another configuration it shows what that controller would have commanded on the same
measurements (its design is computed from that configuration, at the logged rate).

Which samples ran the controller: the first ``control_ticks`` of the log (from its ``shutdown``
event); in a log cut short (no ``shutdown``), every sample but those with an all-NaN filter state
(the loop's marker of a tick on which the controller did not run).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ecp_rt.config import load_config
from ecp_rt.control.controllers import FilterCoefficients
from ecp_rt.control.registry import uses_design
from ecp_rt.control.trajectory import Trajectory, reference_from_spec
from ecp_rt.design.hinf import HinfDesign
from ecp_rt.errors import LogError, UsageError
from ecp_rt.hal.board import Units
from ecp_rt.log.reader import LogReader, open_log
from ecp_rt.log.runlog import (
    build_controller,
    coefficients_from_log,
    design_from_log,
    logged_config,
    reference_from_log,
)
from ecp_rt.runtime.events import EventKind
from ecp_rt.runtime.loop import catch_up, guard_force


@dataclass
class ReplayResult:
    """How the replayed forces compare with the logged ones (N)."""

    log_path: str
    controller: str
    config_source: str
    # "log" (rebuilt from the logged design), "recomputed" (from the config) or "none" (PI)
    design_source: str
    samples: int  # samples replayed (control ticks)
    max_abs_force_diff_n: float
    mean_abs_force_diff_n: float
    rms_force_diff_n: float
    max_diff_t_board_s: float | None  # board time of the largest difference
    logged_peak_force_n: float
    replayed_peak_force_n: float
    # logged positions that differ from counts via Units (0 for an intact log)
    position_mismatches: int
    truncated: bool
    notes: list[str] = field(default_factory=list)
    # per-sample signals, kept when asked for (plots)
    t: np.ndarray | None = None
    q: np.ndarray | None = None  # (n, 2) measured positions
    tau_logged: np.ndarray | None = None
    tau_replayed: np.ndarray | None = None
    xi_logged: np.ndarray | None = None  # (n, 5)
    xi_replayed: np.ndarray | None = None

    @property
    def exact(self) -> bool:
        """Every replayed force equals the logged one."""
        return self.samples > 0 and self.max_abs_force_diff_n == 0.0

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (no per-sample arrays)."""
        keys = (
            "log_path",
            "controller",
            "config_source",
            "design_source",
            "samples",
            "max_abs_force_diff_n",
            "mean_abs_force_diff_n",
            "rms_force_diff_n",
            "max_diff_t_board_s",
            "logged_peak_force_n",
            "replayed_peak_force_n",
            "position_mismatches",
            "truncated",
            "notes",
        )
        return {"exact": self.exact, **{k: getattr(self, k) for k in keys}}


def _from_events(reader: LogReader) -> tuple[int | None, dict[int, list[Trajectory]]]:
    """From one pass over the log's events: the control ticks its ``shutdown`` event counted
    (None without one), and the references set while the experiment ran (``ecp-rt serve``: its
    set point moved, a reference changed) by the seq of the sample before whose step the loop
    applied them."""
    ticks: int | None = None
    changes: dict[int, list[Trajectory]] = {}
    for ev in reader.events():
        if ev.kind == EventKind.SHUTDOWN and "control_ticks" in ev.detail:
            ticks = int(ev.detail["control_ticks"])
        spec = ev.detail.get("applied_reference")
        if spec is None or "seq" not in ev.detail:
            continue
        try:
            reference = reference_from_spec(spec)
        except (UsageError, TypeError, AttributeError) as e:
            where = f"{reader.path}: a logged {ev.kind} event"
            raise LogError(f"{where} cannot be read ({e})") from None
        changes.setdefault(int(ev.detail["seq"]), []).append(reference)
    return ticks, changes


def replay(
    path: str | Path,
    config: str | Path | None = None,
    controller: str | None = None,
    *,
    keep_signals: bool = False,
) -> ReplayResult:
    """Re-run a controller on the measurements of the log at ``path`` and compare its forces.

    ``config``: another configuration to replay with (default: the logged one, bit-exact).
    ``controller``: another controller name (default: the logged one). ``keep_signals``: keep
    per-sample arrays in the result (for plots).
    """
    reader = open_log(path)
    meta = reader.metadata()
    if "experiment" in meta and controller is None:
        raise UsageError(
            f"{path} is an identification experiment "
            f"({meta['experiment'].get('name', '?')}), not a controller run: there is no "
            "controller to replay (fit it with `ecp-rt identify fit`, or pass --controller to "
            "replay one on its measurements)"
        )
    cfg_log = logged_config(reader)
    run = meta.get("run", {})
    name = controller or run.get("controller")
    if not name:
        raise reader.lacks("'run' metadata naming its controller", "pass --controller")
    notes: list[str] = []
    if reader.truncated:
        notes.append(f"the log was cut short ({reader.summary.problem}); replaying what it holds")
    design: HinfDesign | None = None
    coefficients: FilterCoefficients | None = None
    design_source = "none"
    if config is None:
        cfg = cfg_log
        if uses_design(name):
            logged_design = meta.get("design", {})
            if "P" in logged_design:
                design, design_source = design_from_log(logged_design, cfg, str(reader.path)), "log"
                coefficients = coefficients_from_log(logged_design, str(reader.path))
                if coefficients is None:
                    notes.append(
                        "the log holds no discretized filter: recomputed, exact only on the "
                        "numpy/scipy build that ran"
                    )
            else:
                design_source = "recomputed"
    else:
        cfg = load_config(config)
        if cfg.rate_hz != cfg_log.rate_hz:
            notes.append(
                f"loop.rate_hz {cfg.rate_hz:g} Hz of {cfg.source} replaced by the logged rate "
                f"{cfg_log.rate_hz:g} Hz"
            )
            cfg = cfg.with_overrides({"loop": {"rate_hz": cfg_log.rate_hz}}, "logged rate")
        design_source = "recomputed" if uses_design(name) else "none"
    ctl, _ = build_controller(name, cfg, design, coefficients)
    ctl.set_reference(reference_from_log(meta.get("design", {}), str(reader.path)))
    units = Units(cfg_log)  # the counts are the logged rig's: its encoder scale converts them
    n_ctl, changes = _from_events(reader)
    step, to_m = ctl.step, units.counts_to_m
    n = mismatches = 0
    max_diff = sum_abs = sum_sq = 0.0
    max_t: float | None = None
    peak_log = peak_rep = 0.0
    rows: list[tuple[float, ...]] = []
    prev: tuple[int, float, float] | None = None  # the last control sample's seq and positions
    for s in reader.samples():
        if n_ctl is not None:
            if n >= n_ctl:
                break
        elif all(math.isnan(v) for v in s.xi):
            continue
        for reference in changes.pop(s.seq, ()):  # changed online (serve) before this step
            ctl.set_reference(reference)
        c = s.counts
        q1, q2 = to_m((c[0], c[1]))
        if (q1, q2) != tuple(s.q_m):
            mismatches += 1
        if prev is not None and s.seq - prev[0] > 1:  # samples the link lost: as the loop did
            catch_up(step, s.seq - prev[0] - 1, prev[1], prev[2])
        out = step(q1, q2)
        prev = (s.seq, q1, q2)
        tau = guard_force(out.tau)
        d = abs(tau - s.tau_n)
        if d > max_diff or (max_t is None and d == max_diff):
            max_diff, max_t = d, s.t_board_s
        sum_abs += d
        sum_sq += d * d
        peak_log = max(peak_log, abs(s.tau_n))
        peak_rep = max(peak_rep, abs(tau))
        n += 1
        if keep_signals:
            rows.append((s.t_board_s, q1, q2, s.tau_n, tau, *s.xi, *out.xi))
    if n == 0:
        raise reader.lacks("first control sample", "the run stopped before its first control tick")
    res = ReplayResult(
        log_path=str(reader.path),
        controller=name,
        config_source=cfg.source,
        design_source=design_source,
        samples=n,
        max_abs_force_diff_n=max_diff,
        mean_abs_force_diff_n=sum_abs / n,
        rms_force_diff_n=math.sqrt(sum_sq / n),
        max_diff_t_board_s=max_t,
        logged_peak_force_n=peak_log,
        replayed_peak_force_n=peak_rep,
        position_mismatches=mismatches,
        truncated=reader.truncated,
        notes=notes,
    )
    if keep_signals:
        a = np.array(rows, dtype=float).reshape(-1, 15)
        res.t, res.q, res.tau_logged, res.tau_replayed = a[:, 0], a[:, 1:3], a[:, 3], a[:, 4]
        res.xi_logged, res.xi_replayed = a[:, 5:10], a[:, 10:15]
    return res
