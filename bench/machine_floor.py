"""The machine's own timer floor and the timing targets judged against it (bench_loop, bench_link).

Absolute microseconds on a shared VM say more about the VM than about the code, so the loop's
targets are relative to what ``bench/timer_floor.c`` (a C thread that only sleeps to absolute
deadlines) gets from the same machine in the same benchmark run, interleaved with the daemon's
runs: the daemon's lateness p99 within ``floor p99 + margin`` and its overruns at most twice the
floor's over the same time.

Both on the same footing: the daemon measures lateness on a grid set by its earliest sample (its
``t0`` follows the earliest delivery, docs/daemon.md), so the floor is judged on the grid of its
own earliest wake-up (timer_floor.c's second line); the absolute figures are kept for context.
"""

from __future__ import annotations

import re
import statistics
import subprocess
from pathlib import Path
from typing import Any

_FIGURES = (
    r"p50 ([\d.]+) us, p99 ([\d.]+) us, p99.9 ([\d.]+) us, max ([\d.]+) us; periods overrun (\d+)"
)
_ABSOLUTE_RE = re.compile(r"periods\): lateness " + _FIGURES)
_GRID_RE = re.compile(r"as the daemon measures\): lateness " + _FIGURES)
OVERRUN_FACTOR = 2  # the daemon may overrun at most this many times as often as the floor


def c_timer_floor(
    seconds: float, fifo: bool, tmp: Path, rate_hz: float = 1000.0
) -> dict[str, Any] | None:
    """bench/timer_floor.c for ``seconds`` at ``rate_hz``: the kernel timer's own lateness (us) and
    periods overrun; ``fifo`` asks for SCHED_FIFO. None without a C compiler."""
    exe = tmp / "timer_floor"
    if not exe.exists():
        src = Path(__file__).with_name("timer_floor.c")
        built = subprocess.run(
            ["cc", "-O2", "-std=c99", "-o", str(exe), str(src)], capture_output=True, check=False
        )
        if built.returncode:
            return None
    out = subprocess.run(
        [str(exe), f"{rate_hz:g}", f"{seconds:g}", *(["fifo"] if fifo else [])],
        capture_output=True,
        text=True,
        check=False,
    )
    grid, absolute = _GRID_RE.search(out.stdout), _ABSOLUTE_RE.search(out.stdout)
    if grid is None or absolute is None:
        return None
    return {
        **_figures(grid),
        "absolute": _figures(absolute),
        "fifo_refused": "SCHED_FIFO refused" in out.stderr,
    }


def _figures(m: re.Match[str]) -> dict[str, float]:
    keys = ("p50", "p99", "p99.9", "max")
    return {k: float(m[i + 1]) for i, k in enumerate(keys)} | {"overruns": int(m[5])}


def median_floor(floors: list[dict[str, Any] | None]) -> dict[str, Any] | None:
    """Medians of interleaved floor runs (None if the floor could not be measured)."""
    got = [f for f in floors if f is not None]
    if not got:
        return None
    keys = ("p50", "p99", "p99.9", "max", "overruns")
    absolute = {k: statistics.median(f["absolute"][k] for f in got) for k in keys}
    grid = {k: statistics.median(f[k] for f in got) for k in keys}
    return grid | {"absolute": absolute, "runs": len(got)}


def judge(
    label: str,
    p99_us: float,
    overruns: float,
    floor: dict[str, Any] | None,
    margin_us: float,
    overrun_factor: float = OVERRUN_FACTOR,
) -> dict[str, Any]:
    """The verdict on a daemon's median lateness p99 and overruns against the floor measured in the
    same run: ``p99 <= floor p99 + margin_us`` and ``overruns <= overrun_factor x floor
    overruns``."""
    if floor is None:
        return {"label": label, "line": f"judged {label}: no C timer floor (no C compiler?)"}
    p99_limit = floor["p99"] + margin_us
    overrun_limit = overrun_factor * floor["overruns"]
    p99_met, overruns_met = p99_us <= p99_limit, overruns <= overrun_limit
    ratio = overruns / floor["overruns"] if floor["overruns"] else None
    ratio_text = f"{ratio:.1f}x the floor's" if ratio is not None else "floor had none"
    line = (
        f"judged {label}: lateness p99 {p99_us:.0f} us vs floor p99 {floor['p99']:.0f} + "
        f"{margin_us:.0f} = {p99_limit:.0f} us -> {'MET' if p99_met else 'MISSED'} "
        f"(p99 {p99_us / floor['p99']:.2f}x the floor's); overruns {overruns:g} vs "
        f"{overrun_factor:g} x {floor['overruns']:g} = {overrun_limit:g} -> "
        f"{'MET' if overruns_met else 'MISSED'} ({ratio_text})"
    )
    return {
        "label": label,
        "p99_us": p99_us,
        "p99_limit_us": p99_limit,
        "p99_met": p99_met,
        "overruns": overruns,
        "overrun_limit": overrun_limit,
        "overruns_met": overruns_met,
        "overruns_vs_floor": ratio,
        "floor": floor,
        "line": line,
    }
