"""``ecp-rt zero`` logic (ecp_rt.zeroing) on the sim board; over the serial pty in test_hil.py."""

from __future__ import annotations

import pytest

from ecp_rt.config import load_config
from ecp_rt.hal import BoardError
from ecp_rt.zeroing import zero_encoders

CFG = load_config()


def test_zero_confirms_on_a_fresh_sample() -> None:
    still = CFG.with_overrides({"initial": {"x0": [-0.02, 0.0, 0.0, -0.02, 0.0]}})
    res = zero_encoders(still, "sim", None, "2")
    assert res.counts_after == (res.counts_before[0], 0) and res.positions_after_m[1] == 0.0


def test_zero_refuses_moving_carts() -> None:
    moving = CFG.with_overrides({"initial": {"x0": [-0.02, 0.05, 0.0, -0.02, 0.05]}})  # both at 5 cm/s
    with pytest.raises(BoardError, match="was it moving"):
        zero_encoders(moving, "sim", None)


def test_unknown_cart_selection() -> None:
    with pytest.raises(ValueError, match="carts must be one of"):
        zero_encoders(CFG, "sim", None, "3")
