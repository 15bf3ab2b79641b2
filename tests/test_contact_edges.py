"""The contact edges learned from cart 2's starts (ecp_rt/control/contact_edges.py)."""

from __future__ import annotations

import numpy as np
import pytest

from ecp_rt.control.contact_edges import ContactEdges, EdgeLearning

LOWER, UPPER = -0.015, -0.005  # m of deflection y1 - y2: the nominal rig's edges
BREAKAWAY = 5e-4  # m, Fc2 / k
LEARNING = EdgeLearning()


def edges() -> ContactEdges:
    return ContactEdges(LOWER, UPPER, BREAKAWAY, LEARNING)


def push(e: ContactEdges, edge: float, direction: float, *, cart2_moves: bool = True) -> list[bool]:
    """Cart 1 at rest, then moving at 10 mm/s toward cart 2 (resting at 0) and through the
    edge at ``edge`` plus the break-away compression; from there cart 2 goes with it (or, with
    ``cart2_moves`` False, only twitches once). Returns what observe said at each sample."""
    v = 0.01 * direction / 1000.0  # m per sample
    y1 = edge - direction * 0.004  # 4 mm inside the gap
    contact = edge + direction * BREAKAWAY
    said, y2 = [], 0.0
    for _ in range(100):  # at rest
        said.append(e.observe(y1, y2))
    for _ in range(2000):
        y1 += v
        if (y1 - y2 - contact) * direction > 0.0:
            y2 = y1 - contact if cart2_moves else y2 + direction * 4e-5
            if not cart2_moves:
                said.append(e.observe(y1, y2))
                break
        said.append(e.observe(y1, y2))
    if not cart2_moves:
        said.extend(e.observe(y1, y2) for _ in range(200))
    return said


def test_the_edges_start_where_the_configuration_says():
    e = edges()
    assert (e.lower, e.upper) == (LOWER, UPPER)
    assert e.centre == pytest.approx(-0.010) and e.half_gap == pytest.approx(0.005)
    with pytest.raises(ValueError, match="below"):
        ContactEdges(UPPER, LOWER, BREAKAWAY, LEARNING)


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_a_push_from_rest_teaches_the_edge_on_its_side(direction):
    e = edges()
    true_edge = (UPPER - 0.001) if direction > 0 else (LOWER + 0.002)  # a smaller gap
    said = push(e, true_edge, direction)
    assert sum(said) == 1  # learned once, at the start
    learned = e.upper if direction > 0 else e.lower
    # within the motion of a few samples of the true edge (10 um per sample here)
    assert learned == pytest.approx(true_edge, abs=3e-5)
    other = e.lower if direction > 0 else e.upper
    assert other == (LOWER if direction > 0 else UPPER)


def test_a_twitch_of_cart_2_that_does_not_go_on_teaches_nothing():
    e = edges()
    said = push(e, UPPER - 0.001, 1.0, cart2_moves=False)
    assert not any(said) and (e.lower, e.upper) == (LOWER, UPPER)


def test_a_start_against_cart_1s_motion_teaches_nothing():
    """Cart 2 released by a retreating cart 1 (the spring pushes it away) is not a push."""
    e = edges()
    y1 = UPPER + 0.001
    for _ in range(100):
        e.observe(y1, 0.0)
    said = []
    for i in range(1, 100):  # cart 1 retreats, cart 2 springs forward
        said.append(e.observe(y1 - 1e-5 * i, 2e-5 * i))
    assert not any(said) and e.upper == UPPER


def test_encoder_noise_at_rest_teaches_nothing():
    e = edges()
    rng = np.random.default_rng(3)
    count = 1.0 / 226600.0
    for _ in range(20000):
        y2 = round(rng.normal(0.0, 5e-6) / count) * count
        y1 = -0.010 + round(rng.normal(0.0, 5e-6) / count) * count
        assert not e.observe(y1, y2)
    assert (e.lower, e.upper) == (LOWER, UPPER)


def test_an_edge_far_from_the_belief_or_past_the_other_edge_is_refused():
    e = edges()
    assert not any(push(e, UPPER + 0.02, 1.0))  # 20 mm off: beyond tolerance_m
    assert e.upper == UPPER
    e = ContactEdges(LOWER, UPPER, BREAKAWAY, EdgeLearning(tolerance_m=0.05))
    assert not any(push(e, LOWER - 0.001, 1.0))  # an upper edge below the lower one
    assert e.upper == UPPER


def test_reset_forgets_what_was_learned():
    e = edges()
    push(e, UPPER - 0.001, 1.0)
    assert e.upper != UPPER
    e.reset()
    assert (e.lower, e.upper) == (LOWER, UPPER)
