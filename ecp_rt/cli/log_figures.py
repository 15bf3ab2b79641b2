"""The paper-style figures of a run log and of its replay: what ``ecp-rt plot`` and ``ecp-rt
replay --plot`` draw (:func:`ecp_rt.studies.plots.plot_runs`), and through them the dashboard's
experiments."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ecp_rt.studies.plots import RunSignals, plot_runs

if TYPE_CHECKING:
    from ecp_rt.log.replay import ReplayResult


@dataclass
class LogFigures:
    """The figures written of one log, and what a reader should know about them."""

    files: list[Path]
    notes: list[str] = field(default_factory=list)


def log_signals(label: str, rows: Any, qdi: float, qdo: float) -> RunSignals:
    """A log's figure signals from rows of ``(t, q1, q2, xi2, xi5, tau, r1, r2)``: the errors from
    the set points the controller regulated to at each tick (a reference, the soft start), where
    the log has them (``r``, NaN on idle ticks); else from the configured ``qdi``, ``qdo``."""
    import numpy as np

    a = rows
    r1 = np.where(np.isfinite(a[:, 6]), a[:, 6], qdi)
    r2 = np.where(np.isfinite(a[:, 7]), a[:, 7], qdo)
    return RunSignals(
        label, a[:, 0] - a[0, 0], a[:, 1] - r1, a[:, 2] - r2, a[:, 3], a[:, 4], a[:, 5]
    )


def plot_log(log: str | Path, out_dir: str | Path) -> LogFigures:
    """The figures of the run log ``log`` (also one cut short) in ``out_dir``, named after it. A
    log without samples is a :class:`~ecp_rt.errors.LogError`; one without a readable
    configuration is plotted against the default set points, with a note."""
    import numpy as np

    from ecp_rt.config import load_config
    from ecp_rt.errors import LogError
    from ecp_rt.log.reader import open_log
    from ecp_rt.log.runlog import logged_config
    from ecp_rt.studies.scenarios import SETTLING_BAND_M

    reader = open_log(log)
    rows = [(s.t_board_s, *s.q_m, s.xi[1], s.xi[4], s.tau_n, *s.r_m) for s in reader.samples()]
    if not rows:
        raise reader.lacks("first sample", "nothing to plot")
    notes = []
    try:
        cfg = logged_config(reader)
    except LogError as e:
        notes.append(f"{e}; using the default set points")
        cfg = load_config()
    label = reader.metadata().get("run", {}).get("controller") or Path(log).stem
    sig = log_signals(label, np.array(rows, dtype=float), cfg.qdi, cfg.qdo)
    title = f"run log {Path(log).name} ({label})"
    files = plot_runs([sig], out_dir, Path(log).stem, title, band_m=SETTLING_BAND_M)
    if reader.truncated:
        notes.append(
            f"{reader.path} was cut short ({reader.summary.problem}); plotted what it holds"
        )
    return LogFigures(files, notes)


def plot_replay(res: ReplayResult, out_dir: str | Path) -> list[Path]:
    """The figures of a replay (``keep_signals=True``): the logged run and the replayed
    controller on the same measurements."""
    from ecp_rt.log.reader import open_log
    from ecp_rt.log.runlog import logged_config
    from ecp_rt.studies.scenarios import SETTLING_BAND_M

    t_board, q, xi_logged, xi_replayed = res.t, res.q, res.xi_logged, res.xi_replayed
    tau_logged, tau_replayed = res.tau_logged, res.tau_replayed
    if (
        t_board is None
        or q is None
        or xi_logged is None
        or xi_replayed is None
        or tau_logged is None
        or tau_replayed is None
    ):
        raise ValueError("plot_replay needs a replay with keep_signals=True")
    cfg = logged_config(open_log(res.log_path))
    t = t_board - t_board[0]
    x1, x4 = q[:, 0] - cfg.qdi, q[:, 1] - cfg.qdo
    runs = [
        RunSignals("logged", t, x1, x4, xi_logged[:, 1], xi_logged[:, 4], tau_logged),
        RunSignals(
            f"replayed ({res.controller})",
            t,
            x1,
            x4,
            xi_replayed[:, 1],
            xi_replayed[:, 4],
            tau_replayed,
        ),
    ]
    title = f"replay of {Path(res.log_path).name} ({res.controller})"
    return plot_runs(
        runs, out_dir, f"{Path(res.log_path).stem}_replay", title, band_m=SETTLING_BAND_M
    )
