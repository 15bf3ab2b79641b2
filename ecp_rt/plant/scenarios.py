"""The paper's scenarios as the external force each puts on the carts (eq 45): what a simulated
board or a study applies, by name."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class SinusoidalDisturbance:
    """``w(t) = (a1 sin(omega t + p1), a2 sin(omega t + p2))`` in N: a disturbance the plant can
    integrate exactly (any other callable is integrated with sub-steps)."""

    omega: float  # rad/s
    amplitudes: tuple[float, float]  # N on cart 1, cart 2
    phases: tuple[float, float] = (0.0, 0.0)  # rad

    def __call__(self, t: float) -> tuple[float, float]:
        """The forces at time ``t`` (s)."""
        (a1, a2), (p1, p2) = self.amplitudes, self.phases
        return (a1 * math.sin(self.omega * t + p1), a2 * math.sin(self.omega * t + p2))


_NO_DISTURBANCE = SinusoidalDisturbance(omega=0.0, amplitudes=(0.0, 0.0))
# eq 45: w11 = 0.2 sin(10 t) N on cart 1, nothing on cart 2 (a sinusoid: integrated exactly)
_PAPER_PERTURBATION = SinusoidalDisturbance(omega=10.0, amplitudes=(0.2, 0.0))


@dataclass(frozen=True)
class Scenario:
    """A named experiment: the external force w1(t) acting on the carts."""

    name: str
    description: str
    disturbance: Callable[[float], tuple[float, float]]


# Both start from the configuration's initial.x0; the paper's, the default, is x = (-0.03, 0, 0,
# -0.02, 0): d = x1 - x4 = -c, so the spring starts compressed by c/2 (5 mm) and both carts break
# away at t = 0, cart 2 first pushed away from its set point.
SCENARIOS: dict[str, Scenario] = {
    "unperturbed": Scenario("unperturbed", "paper Fig. 6: no external force", _NO_DISTURBANCE),
    "perturbed": Scenario(
        "perturbed", "paper Fig. 7/8: w11 = 0.2 sin(10 t) N (eq 45)", _PAPER_PERTURBATION
    ),
}
