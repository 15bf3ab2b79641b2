"""Long work is never silent: a bar on a terminal, a plain line every few seconds elsewhere, for
the sweep, the report's sweeps and the fit."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

from ecp_rt.progress import Heartbeat, Progress


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_off_a_terminal_a_plain_line_when_due_and_at_the_end() -> None:
    out = io.StringIO()
    p = Progress(3, "runs", stream=out, interval_s=3600.0)
    p.advance()
    p.advance(failed=True)
    assert out.getvalue() == ""  # not due yet
    p.advance()
    p.end()
    assert out.getvalue().splitlines() == [
        "progress: 3/3 runs, 1 failed, " + out.getvalue().split(", ", 2)[2].strip()
    ]
    assert "\r" not in out.getvalue()


def test_on_a_terminal_a_bar_redrawn_in_place() -> None:
    out = Terminal()
    p = Progress(2, stream=out, interval_s=0.0)
    p.advance()
    p.advance()
    p.end()
    text = out.getvalue()
    assert text.count("\r[") == 2 and "2/2 runs" in text and text.endswith("\n")


def test_a_heartbeat_says_what_is_done_at_most_every_interval() -> None:
    out = io.StringIO()
    h = Heartbeat("identify fit", stream=out, interval_s=3600.0)
    h.beat("starting", force=True)
    h.beat("stage 1")  # too soon
    assert out.getvalue().splitlines() == ["identify fit: starting (0 s)"]


def test_a_sweep_piped_to_a_file_reports_its_progress(tmp_path: Path) -> None:
    spec = tmp_path / "tiny.toml"
    spec.write_text(
        '[sweep]\nrigs = 3\nseed = 1\nduration_s = 1.5\ncontrollers = ["pid"]\n'
        'scenarios = ["unperturbed"]\n[vary]\n"plant.m1" = {scale = [0.9, 1.1]}\n'
    )
    r = subprocess.run(
        [sys.executable, "-m", "ecp_rt.cli.main", "sweep", str(spec), "--jobs", "1", "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "progress: 3/3 runs, 0 failed" in r.stderr
