"""The soft-start reference path: a minimum-jerk approach, its derivatives consistent."""

from __future__ import annotations

import numpy as np
import pytest

from ecp_rt.control.reference import AT_REST, SoftStart, minimum_jerk


def test_minimum_jerk_starts_and_ends_at_rest() -> None:
    assert minimum_jerk(0.0) == (0.0, 0.0, 0.0)
    assert minimum_jerk(1.0) == (1.0, 0.0, 0.0)
    assert minimum_jerk(-0.5) == (0.0, 0.0, 0.0) and minimum_jerk(2.0) == (1.0, 0.0, 0.0)
    s, ds, dds = minimum_jerk(0.5)
    assert s == pytest.approx(0.5) and ds == pytest.approx(1.875) and dds == pytest.approx(0.0)


def test_the_derivatives_are_the_derivatives() -> None:
    path = SoftStart(start_offset=-0.02, duration_s=0.8)
    t = np.linspace(0.0, 1.0, 20001)
    points = np.array([path.at(float(ti)) for ti in t])
    dt = t[1] - t[0]
    np.testing.assert_allclose(np.gradient(points[:, 0], dt), points[:, 1], atol=2e-6)
    np.testing.assert_allclose(np.gradient(points[:, 1], dt), points[:, 2], atol=2e-4)
    assert points[0, 0] == pytest.approx(-0.02) and points[-1, 0] == 0.0
    assert np.all(np.diff(points[:, 0]) >= 0.0)  # monotone: never past the set point
    assert np.max(points[:, 1]) == pytest.approx(1.875 * 0.02 / 0.8, rel=1e-6)


def test_a_zero_duration_is_the_step() -> None:
    assert SoftStart(0.03, 0.0).at(0.0) is AT_REST
    with pytest.raises(ValueError, match="not >= 0"):
        SoftStart(0.03, -1.0)
