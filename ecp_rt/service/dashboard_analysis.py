"""What the dashboard shows of a finished experiment beyond its downloads: its paper-style figures
and its replay (the controller re-run on the log's measurements), made by ``ecp-rt plot`` and
``ecp-rt replay --plot --json`` themselves, run as child processes (``python -m ecp_rt.cli``): the
service holds no plotting code and no matplotlib, and a figure that fails cannot take it down.

Both read a log and cost seconds for a long one, so they run one at a time from a worker thread
of their own (the child inherits its niceness, the dashboard's), and their results are kept for
the last :data:`KEEP` logs (until the log changes on disk).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ecp_rt.errors import LogError

# the figures ``ecp-rt plot`` writes, ``<log stem>_<figure>.png`` (ecp_rt.studies.plots.plot_runs)
FIGURES = ("position_errors", "estimated_velocities", "control_force")
ANALYSIS_TIMEOUT_S = 600.0  # a replay of an hour's log takes about a minute
KEEP = 8  # logs whose analyses are kept


@dataclass(frozen=True)
class Analysis:
    """A log's figures (PNG bytes by figure name) and, for a replay, its summary."""

    figures: dict[str, bytes]
    summary: dict[str, Any]


class ExperimentAnalyses:
    """Figures and replays of the logs in ``log_dir``, one at a time, the latest kept."""

    def __init__(self, log_dir: Path) -> None:
        self._log_dir = log_dir
        self._kept: OrderedDict[tuple[str, str, int, int], Analysis] = OrderedDict()
        # started from the dashboard's thread, whose niceness it inherits
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dashboard-analysis")

    def log_path(self, name: str) -> Path | None:
        """The log ``name`` of the log directory, or None if there is none by that name (a name
        with a path in it names none)."""
        path = self._log_dir / name
        if "/" in name or not name.endswith(".mcap") or not path.is_file():
            return None
        return path

    def analysis(self, path: Path, kind: str) -> Analysis:
        """``kind`` ``"figures"`` or ``"replay"`` of the log at ``path`` (on the worker thread:
        :attr:`executor`). A log that cannot be read or replayed raises its EcpRtError."""
        st = path.stat()
        key = (path.name, kind, st.st_mtime_ns, st.st_size)
        kept = self._kept.get(key)
        if kept is None:
            kept = _figures(path) if kind == "figures" else _replay(path)
            self._kept[key] = kept
            while len(self._kept) > KEEP:
                self._kept.popitem(last=False)
        self._kept.move_to_end(key)
        return kept

    def close(self) -> None:
        """Stop the worker thread (an analysis under way finishes first)."""
        self.executor.shutdown(wait=True, cancel_futures=True)


def _cli(*args: str) -> str:
    """``ecp-rt ARGS`` in a child process: its standard output, or a LogError (the log could not
    be analysed) with the last line it wrote to standard error."""
    try:
        done = subprocess.run(
            [sys.executable, "-m", "ecp_rt.cli", *args],
            capture_output=True,
            text=True,
            timeout=ANALYSIS_TIMEOUT_S,
            check=False,
        )
    except subprocess.TimeoutExpired:
        raise LogError(f"ecp-rt {args[0]} took over {ANALYSIS_TIMEOUT_S:g} s") from None
    if done.returncode != 0:
        lines = done.stderr.strip().splitlines() or [f"exit {done.returncode}"]
        raise LogError(lines[-1].removeprefix("ecp-rt: "))
    return done.stdout


def _figures(path: Path) -> Analysis:
    with tempfile.TemporaryDirectory(prefix="ecp-rt-figures-") as tmp:
        files = [Path(line) for line in _cli("plot", str(path), "-o", tmp).splitlines()]
        return Analysis(_by_figure(files), {})


def _replay(path: Path) -> Analysis:
    with tempfile.TemporaryDirectory(prefix="ecp-rt-replay-") as tmp:
        summary = json.loads(_cli("replay", str(path), "--plot", tmp, "--json"))
        files = [Path(f) for f in summary.pop("plots")]
        return Analysis(_by_figure(files), summary)


def _by_figure(files: list[Path]) -> dict[str, bytes]:
    """PNG bytes by figure name (plot_runs names its files ``<stem>_<figure>.png``)."""
    out = {}
    for f in files:
        name = next(n for n in FIGURES if f.stem.endswith(f"_{n}"))
        out[name] = f.read_bytes()
    return out
