"""Paper-style PNG figures (Fig. 5-8): position errors, estimated velocities, control force,
transmitted force.

Every function takes plain arrays so that a simulation trace and a logged run plot the same way.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ecp_rt.errors import OutputError


@dataclass
class RunSignals:
    """The signals a paper-style figure needs, one row per sample."""

    label: str
    t: np.ndarray  # s
    x1: np.ndarray  # m, cart-1 position error
    x4: np.ndarray  # m, cart-2 position error
    xi2: np.ndarray  # m/s, estimated cart-1 velocity
    xi5: np.ndarray  # m/s, estimated cart-2 velocity
    tau: np.ndarray  # N, applied force


def pyplot() -> Any:
    """matplotlib's pyplot on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def output_dir(out_dir: str | Path) -> Path:
    """``out_dir``, created if needed (an :class:`OutputError` if it cannot be)."""
    path = Path(out_dir)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create plot directory {path}: {exc.strerror or exc}") from None
    return path


def save_figure(fig: Any, path: Path) -> Path:
    """Save ``fig`` as a PNG at ``path`` and close it (an :class:`OutputError` if it cannot be
    written)."""
    plt = pyplot()
    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise OutputError(f"cannot write figure {path}: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
    return path


def plain_axis(ax: Any) -> None:
    """Tick labels as the values themselves: no offset (``+3e1``) and no scientific notation."""
    ax.ticklabel_format(axis="y", useOffset=False, style="plain")


def plot_runs(
    runs: list[RunSignals],
    out_dir: str | Path,
    stem: str,
    title: str,
    band_m: float | None = None,
) -> list[Path]:
    """Three figures like the paper's Fig. 6-8, one curve per run: errors, velocity estimates,
    force; each file named ``<stem>_<figure>.png`` and titled ``<title>: <figure>``. ``band_m``:
    the settling band drawn about x4 = 0 (+-, in metres)."""
    plt = pyplot()
    out = output_dir(out_dir)
    files = []
    panels = [
        ("position_errors", [("x1", "x1 (mm)"), ("x4", "x4 (mm)")], 1e3),
        ("estimated_velocities", [("xi2", "xi2 (m/s)"), ("xi5", "xi5 (m/s)")], 1.0),
        ("control_force", [("tau", "tau (N)")], 1.0),
    ]
    for name, signals, scale in panels:
        fig, axes = plt.subplots(
            len(signals), 1, figsize=(7, 2.6 * len(signals)), sharex=True, squeeze=False
        )
        for ax, (attr, ylabel) in zip(axes[:, 0], signals):
            for run in runs:
                ax.plot(run.t, getattr(run, attr) * scale, label=run.label, linewidth=1.0)
            if attr == "x4" and band_m is not None:
                ax.axhspan(
                    -band_m * scale,
                    band_m * scale,
                    color="tab:green",
                    alpha=0.15,
                    label=f"settling band +-{band_m * 1e3:g} mm",
                )
            ax.set_ylabel(ylabel)
            ax.grid(True, alpha=0.4)
            plain_axis(ax)
            ax.legend(loc="best", fontsize=8)
        axes[-1, 0].set_xlabel("t (s)")
        fig.suptitle(f"{title}: {name.replace('_', ' ')}")
        fig.tight_layout()
        files.append(save_figure(fig, out / f"{stem}_{name}.png"))
    return files


def plot_transmitted_force(
    t: np.ndarray,
    deadzone: np.ndarray,
    smooth: np.ndarray,
    out_dir: str | Path,
    stem: str,
    title: str,
) -> Path:
    """Fig. 5: transmitted force of the dead-zone model (the plant) against the smooth
    approximation."""
    plt = pyplot()
    out = output_dir(out_dir)
    fig, ax = plt.subplots(figsize=(7, 3))
    ax.plot(t, deadzone, label="dead zone (eq 2/3)", linewidth=1.0)
    ax.plot(t, smooth, "--", label="smooth approximation (eq 4/5)", linewidth=1.0)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("T (N)")
    ax.grid(True, alpha=0.4)
    plain_axis(ax)
    ax.legend(fontsize=8)
    fig.suptitle(f"{title}: transmitted force")
    fig.tight_layout()
    return save_figure(fig, out / f"{stem}_transmitted_force.png")
