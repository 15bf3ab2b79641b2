"""``ecp-rt status`` and ``ecp-rt zero`` (ecp_rt.hal.boardtools) on the sim board; over the serial
pty in test_hil.py."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import pytest
from hil_support import REPO

from ecp_rt.config import load_config
from ecp_rt.hal.board import BoardError, Status
from ecp_rt.hal.boardtools import BoardReport, board_status, status_names, zero_encoders

CFG = load_config()


def test_zero_confirms_on_a_fresh_sample() -> None:
    still = CFG.with_overrides({"initial": {"x0": [-0.02, 0.0, 0.0, -0.02, 0.0]}})
    res = zero_encoders(still, "sim", None, "2")
    assert res.counts_after == (res.counts_before[0], 0) and res.positions_after_m[1] == 0.0


def test_zero_refuses_moving_carts() -> None:
    # both at 5 cm/s
    moving = CFG.with_overrides({"initial": {"x0": [-0.02, 0.05, 0.0, -0.02, 0.05]}})
    with pytest.raises(BoardError, match="was it moving"):
        zero_encoders(moving, "sim", None)


def test_unknown_cart_selection() -> None:
    with pytest.raises(ValueError, match="carts must be one of"):
        zero_encoders(CFG, "sim", None, "3")


def test_status_reports_and_watches_on_the_board_clock() -> None:
    reports: list[BoardReport] = []
    last = board_status(CFG, "sim", None, watch_s=0.35, every_s=0.1, on_report=reports.append)
    assert [round(r.t_board_s, 3) for r in reports] == [0.0, 0.1, 0.2, 0.3] and last is reports[-1]
    first = reports[0]
    assert first.counts == (-2266, 2266) and first.positions_m == pytest.approx(
        (-0.01, 0.01), abs=1e-5
    )
    assert first.applied_force_n == 0.0 and first.status == [] and first.sample_rate_hz == 1000.0
    # the simulated carts relax from the initial deflection
    assert reports[-1].counts != first.counts


def test_status_names() -> None:
    assert (
        status_names(int(Status.ENABLED | Status.ESTOP)) == ["ENABLED", "ESTOP"]
        and status_names(0) == []
    )


@pytest.mark.hardware_like
def test_sigterm_ends_an_open_ended_watch_cleanly() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "ecp_rt.cli.main", "status", "--watch", "--json"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        first, second = json.loads(proc.stdout.readline()), json.loads(proc.stdout.readline())
        assert second["seq"] - first["seq"] == 100
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0, proc.stderr.read() if proc.stderr else ""
    finally:
        proc.kill()
