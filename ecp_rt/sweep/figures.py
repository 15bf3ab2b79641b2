"""Figures of a sweep: settling-time histograms per controller, and the settling time against the
two varied parameters it depends on most (largest |Spearman rank correlation|)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ecp_rt.studies.plots import output_dir, pyplot, save_figure
from ecp_rt.sweep.engine import SweepResult
from ecp_rt.sweep.spec import Sweep
from ecp_rt.sweep.table import param_column


def _settling(rows: list[dict[str, Any]], horizon: float) -> np.ndarray:
    """Settling times, a run that never settled at the horizon (drawn in the last bin)."""
    return np.array(
        [horizon if r["settling_time_s"] is None else r["settling_time_s"] for r in rows],
        dtype=float,
    )


def _ranks(x: np.ndarray) -> np.ndarray:
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(len(x))
    return ranks


def influence(sweep: Sweep, rows: list[dict[str, Any]]) -> list[tuple[str, float]]:
    """Varied keys by |Spearman correlation| with the settling time, strongest first."""
    ok = [r for r in rows if r["error"] is None]
    if len(ok) < 3:
        return []
    st = _ranks(_settling(ok, sweep.duration_s))
    out = []
    for key in sweep.varied_keys():
        x = np.array([r[key] for r in ok], dtype=float)
        if np.ptp(x) == 0 or np.ptp(st) == 0:
            continue
        rho = float(np.corrcoef(_ranks(x), st)[0, 1])
        if math.isfinite(rho):
            out.append((key, rho))
    return sorted(out, key=lambda kv: -abs(kv[1]))


def plot_sweep(sweep: Sweep, result: SweepResult, out_dir: str | Path) -> list[Path]:
    """Write the sweep's figures into ``out_dir``; returns the files."""
    plt = pyplot()
    out = output_dir(out_dir)
    files = []
    horizon = sweep.duration_s
    bins = np.linspace(0.0, horizon, 41)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for controller in sweep.controllers:
        rows = [r for r in result.rows if r["controller"] == controller and r["error"] is None]
        if rows:
            ax.hist(_settling(rows, horizon), bins=bins, histtype="step", label=controller)
    ax.set_xlabel(f"settling time to +-{sweep.band_m * 1e3:g} mm (s; {horizon:g} = never)")
    ax.set_ylabel("runs")
    ax.grid(True, alpha=0.4)
    ax.legend(fontsize=8)
    fig.suptitle(f"settling time, {len({r['rig_id'] for r in result.rows})} rigs")
    fig.tight_layout()
    files.append(save_figure(fig, out / "sweep_settling_histogram.png"))

    first = sweep.controllers[0]
    rows = [r for r in result.rows if r["controller"] == first and r["error"] is None]
    top = influence(sweep, rows)[:2]
    if top:
        fig, axes = plt.subplots(1, len(top), figsize=(4.5 * len(top), 3.5), squeeze=False)
        st = _settling(rows, horizon)
        for ax, (key, rho) in zip(axes[0], top, strict=True):
            ax.scatter([r[key] for r in rows], st, s=6, alpha=0.6)
            ax.set_xlabel(param_column(key))
            ax.set_ylabel("settling time (s)")
            ax.set_title(f"Spearman rho {rho:+.2f}", fontsize=9)
            ax.grid(True, alpha=0.4)
        fig.suptitle(f"{first}: settling time against the most influential parameters")
        fig.tight_layout()
        files.append(save_figure(fig, out / "sweep_settling_vs_parameters.png"))
    return files
