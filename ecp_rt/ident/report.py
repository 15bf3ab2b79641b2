"""What a fit produces: the TOML overlay for ``--config`` with its provenance, and the figures of
measured against simulated positions."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from ecp_rt import __version__
from ecp_rt.ident.fit import (
    EXTENSIONS,
    FitResult,
    plant_config,
    simulate_segment,
    unit_label,
    value_limits,
)
from ecp_rt.ident.logs import ExperimentLog
from ecp_rt.studies.plots import output_dir, pyplot, save_figure


def overlay_toml(
    result: FitResult, logs: list[ExperimentLog], held_out: list[ExperimentLog]
) -> str:
    """The ``[plant]`` overlay of the fit: values with units and 95 % intervals as comments, the
    logs' SHA-256, the residuals and the correlations that matter as a header."""
    now = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    lines = [
        f"# Identified by `ecp-rt identify fit` (ecp-rt {__version__}) on {now}.",
        "# Use it as `--config` (merged over the defaults), e.g. `ecp-rt design --config F`.",
        "# Logs fitted (SHA-256, experiment, added mass, residual RMS in encoder counts):",
    ]
    for log in logs:
        rms = result.residual_rms_counts[str(log.path)]
        lines.append(
            f"#   {log.path}  {log.sha256}  {log.experiment}  +{log.added_mass_kg:g} kg  {rms:.2f}"
        )
    for log in held_out:
        rms = result.held_out_rms_counts[str(log.path)]
        lines.append(
            f"# Held out (predicted, not fitted): {log.path}  {log.sha256}  {log.experiment}  "
            f"{rms:.2f} counts RMS"
        )
    method = "cluster jackknife over the pieces" + (
        ", with the model term (the model does not explain the logs)" if result.model_term else ""
    )
    lines.append(
        f"# {result.segments} pieces, {result.evaluations} simulations of them all, "
        f"{result.wall_s:.0f} s; intervals: {method}."
    )
    lines.append(f"# Model: {model_description(result)}.")
    if result.diagnosis is not None:
        lines.append(f"# Diagnosis: {result.diagnosis.verdict}.")
    lines += [f"# Warning: {w}." for w in result.interval_warnings]
    pairs = result.strong_correlations()
    if pairs:
        lines.append(
            "# Correlations of the estimates: "
            + ", ".join(f"{a} ~ {b} {r:+.2f}" for a, b, r in pairs)
        )
    lines += ["", "[plant]"]
    for p in result.params:
        v, ci = result.values[p], result.ci95[p]
        lines.append(f"{p} = {v:.6g}".ljust(24) + f"# {unit_label(p)}, 95 %: +-{ci:.3g}")
    return "\n".join(lines) + "\n"


def model_description(result: FitResult) -> str:
    """Which model the fit used and why, in words (the extensions chosen and the others tried)."""
    term = (
        "; the intervals include the model term (how far the estimates moved with the model)"
        if result.model_term
        else ""
    )
    return _which_model(result) + term


def _which_model(result: FitResult) -> str:
    if not result.extensions:
        tried = [c for c in result.candidates if c.extensions]
        if not tried:
            return "the plain model (dead zone, Coulomb and viscous friction)"
        return (
            "the plain model; no extension predicted the pieces better by the margin "
            f"({', '.join('+'.join(c.extensions) for c in tried)} tried)"
        )
    added = " and ".join(f"{e} ({EXTENSIONS[e].meaning})" for e in result.extensions)
    if not result.candidates:
        return f"the plain model with {added} (as asked)"
    return f"the plain model with {added}, chosen by its leave-one-piece-out prediction loss"


SWEEP_RIGS = 200  # rigs of the sweep over the identified intervals


def sweep_toml(result: FitResult, overlay: Path, sweep_path: Path) -> str:
    """A sweep file (`ecp-rt sweep`) over the fit's 95 % intervals: every plant parameter drawn
    uniformly within its interval, the controllers designed from the overlay, both scenarios."""
    try:
        config = overlay.resolve().relative_to(sweep_path.resolve().parent)
    except ValueError:
        config = overlay.resolve()
    lines = [
        "# Rigs within the 95 % intervals of `ecp-rt identify fit`: is the controller designed",
        f"# from {overlay.name} safe on all of them? Run: ecp-rt sweep {sweep_path.name} --json",
        "[sweep]",
        f"rigs = {SWEEP_RIGS}",
        "seed = 1",
        "duration_s = 20.0",
        'controllers = ["hinf"]',
        'scenarios = ["unperturbed", "perturbed"]',
        f'config = "{config}"',
        "",
        "[vary]",
    ]
    for p in result.params:
        v, ci = result.values[p], result.ci95[p]
        low, high = value_limits(p)
        lo, hi = max(v - ci, low), min(v + ci, high)
        lines.append(f'"plant.{p}" = {{uniform = [{lo:.10g}, {hi:.10g}]}}')
    return "\n".join(lines) + "\n"


def plot_fit(result: FitResult, logs: list[ExperimentLog], out_dir: str | Path) -> list[Path]:
    """One PNG per log: measured positions of both carts and the fitted model's pieces."""
    plt = pyplot()
    out = output_dir(out_dir)
    paths = []
    for log in logs:
        cfg = plant_config(log.config, result.values, log.added_mass_kg)
        t = np.arange(len(log.q)) / log.rate_hz
        lag = result.values.get("amp_lag_s", 0.0)
        sims = [simulate_segment(cfg, log, seg, log.delay_samples, lag) for seg in log.segments]
        fig, axes = plt.subplots(2, 1, sharex=True, figsize=(10, 6))
        for cart, ax in enumerate(axes):
            ax.plot(t, log.q[:, cart] * 1e3, color="0.6", lw=1.0, label="measured")
            for k, (seg, sim) in enumerate(zip(log.segments, sims, strict=True)):
                ts = t[seg.start + 1 : seg.stop]
                ax.plot(
                    ts,
                    sim[:, cart] * 1e3,
                    color="C0",
                    lw=0.8,
                    label="fitted model" if k == 0 else None,
                )
            ax.set_ylabel(f"cart {cart + 1} (mm)")
            ax.grid(alpha=0.3)
        axes[0].legend(loc="upper right")
        axes[0].set_title(f"{log.experiment}: {log.path.name}")
        axes[-1].set_xlabel("time (s)")
        paths.append(save_figure(fig, out / f"fit-{log.path.stem}.png"))
    return paths
