"""The identification experiments: what each does, what it identifies, and the controller that runs
it in the daemon's loop (``ecp-rt identify run``).

Each experiment is a list of moves of cart 1 (:mod:`ecp_rt.ident.moves`), every one starting from
rest after a dwell, relative to where the carts are when the experiment begins. Cart 2 is moved only
through the backlash, as on the rig. The loop's own checks (travel, force limit, jumps, faults)
hold as in any run; on top, an experiment refuses to start when its planned reach from where cart 1
stands would leave the travel (minus a margin), stops as soon as a cart comes within half that
margin of a limit, and never asks for more than its own force ceiling.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ecp_rt.config import RigConfig
from ecp_rt.control.controllers import Controller, ControlOutput
from ecp_rt.control.reference import Path
from ecp_rt.errors import UsageError
from ecp_rt.ident.moves import BreakAway, Chirp, Dwell, Move, MoveContext, Track
from ecp_rt.runtime.plan import RunPlan
from ecp_rt.runtime.stop import StopKind, StopReason

TRAVEL_MARGIN_M = 0.01  # room kept from each travel limit by an experiment's plan
VELOCITY_FILTER_HZ = 50.0  # corner of cart 1's velocity estimate


@dataclass(frozen=True)
class ExperimentDef:
    """One experiment of the plan."""

    name: str
    summary: str
    identifies: tuple[str, ...]  # the plant keys it carries information on
    moves: tuple[Move, ...]

    @property
    def max_duration_s(self) -> float:
        """The longest it can take (every move to its time limit)."""
        return sum(m.max_duration_s() for m in self.moves)

    @property
    def force_range_n(self) -> float:
        """The largest force it asks for (N)."""
        return max((m.peak_force_n() for m in self.moves), default=0.0)

    def reach_m(self) -> tuple[float, float]:
        """How far below and above its start cart 1 may go over the whole experiment (m), moves
        adding up."""
        pos = low = high = 0.0
        for m in self.moves:
            below, above = m.reach_m()
            low, high = min(low, pos - below), max(high, pos + above)
            pos += m.displacement_m()
        return -low, high

    def describe(self) -> dict[str, Any]:
        """The definition as plain data (the log's ``experiment`` metadata record)."""
        return {
            "name": self.name,
            "summary": self.summary,
            "identifies": list(self.identifies),
            "max_duration_s": self.max_duration_s,
            "force_range_n": self.force_range_n,
            "moves": [{"move": type(m).__name__, **vars(m)} for m in self.moves],
        }


def _alternating(*pair: tuple[Move, ...], times: int) -> tuple[Move, ...]:
    return tuple(m for _ in range(times) for moves in pair for m in moves)


def _passes(speed: float, distance: float = 0.03) -> tuple[Move, ...]:
    return (
        Track(distance, speed),
        Dwell(0.5),
        Track(-distance, speed),
        Dwell(0.5),
    )


def _bump(sign: float) -> tuple[Move, ...]:
    """Cart 1 runs 15 mm at 150 mm/s and stops hard: on the way it meets cart 2 and kicks it
    through the spring, and cart 2 slides on alone to rest."""
    return (
        Track(sign * 0.015, 0.15, accel_m_s2=3.0, kp_n_m=600.0, max_force_n=5.0, settle_s=0.5),
        Dwell(1.0),
    )


EXPERIMENTS: dict[str, ExperimentDef] = {
    e.name: e
    for e in (
        ExperimentDef(
            "breakaway",
            "force ramps on cart 1 (0.5 N/s) until it moves, 3 in each direction",
            ("fc1",),
            _alternating(
                (Dwell(0.5), BreakAway(+1.0, 0.5, 2.0), Dwell(1.0)),
                (Dwell(0.5), BreakAway(-1.0, 0.5, 2.0), Dwell(1.0)),
                times=3,
            ),
        ),
        ExperimentDef(
            "velocity",
            "constant-speed passes of cart 1 (20, 50, 100 mm/s over 30 mm, both ways), pushing "
            "cart 2 once the gap closes",
            ("sigma01", "fc1", "sigma02", "fc2"),
            (Dwell(0.5), *tuple(m for v in (0.02, 0.05, 0.1) for m in _passes(v))),
        ),
        ExperimentDef(
            "chirp",
            "a 1.5 N chirp force on cart 1, 4 to 12 Hz in 8 s, about its start (within the gap)",
            ("m1", "sigma01", "force_scale"),
            (Dwell(0.5), Chirp(1.5, 4.0, 12.0, 8.0), Dwell(0.5)),
        ),
        ExperimentDef(
            "gap",
            "slow traverses of cart 1 (4 mm/s) until cart 2 moves, twice to each contact edge",
            ("c", "ab", "k", "fc2"),
            _alternating(
                (Track(0.03, 0.004, stop_on_cart2_m=3e-4), Dwell(0.5)),
                (Track(-0.05, 0.004, stop_on_cart2_m=3e-4), Dwell(0.5)),
                times=2,
            ),
        ),
        ExperimentDef(
            "bump",
            "cart 1 runs 15 mm at 150 mm/s into cart 2 and stops hard: cart 2 rides the spring "
            "and slides to rest; twice each way",
            ("k", "m2", "sigma02", "fc2"),
            _alternating(_bump(+1.0), _bump(-1.0), times=2),
        ),
    )
}


RECOMMENDED_ADDED_MASS_KG = 2.0  # the ECP-210's four 500 g brass weights on cart 1
ZERO_POSE = (
    "once, before the first experiment: both carts at rest near the middle of the travel, cart 1 "
    "anywhere in its gap to cart 2 (e.g. in the middle), then `ecp-rt zero`; do not zero again "
    "until the fit and the first closed loop are done (a+b is relative to this zero)"
)


@dataclass(frozen=True)
class PlanStep:
    """One run of the identification plan: the experiment, the mass on cart 1, and what the
    person at the rig does before it."""

    experiment: str
    added_mass_kg: float
    before: str

    def room_m(self) -> tuple[float, float]:
        """Room cart 1 needs below and above where it starts (m): its reach and the margin."""
        below, above = EXPERIMENTS[self.experiment].reach_m()
        return below + TRAVEL_MARGIN_M, above + TRAVEL_MARGIN_M

    def describe(self, number: int) -> dict[str, Any]:
        """The step as plain data (``identify plan --json``)."""
        below, above = self.room_m()
        args = ["identify", "run", self.experiment]
        if self.added_mass_kg:
            args += ["--added-mass-kg", f"{self.added_mass_kg:g}"]
        return {
            "step": number,
            "experiment": self.experiment,
            "added_mass_kg": self.added_mass_kg,
            "before": self.before,
            "pose": {
                "carts": "at rest, where the previous step left them or moved by hand",
                "cart1_room_below_m": below,
                "cart1_room_above_m": above,
            },
            "max_duration_s": EXPERIMENTS[self.experiment].max_duration_s,
            "args": args,
        }


def plan_steps(added_mass_kg: float = RECOMMENDED_ADDED_MASS_KG) -> list[PlanStep]:
    """The plan in its order: every experiment once without added mass, then the chirp again
    with ``added_mass_kg`` on cart 1 (which separates m1 from the force scale)."""
    steps = [
        PlanStep(name, 0.0, "nothing on cart 1 but its usual load; carts at rest")
        for name in EXPERIMENTS
    ]
    steps.append(
        PlanStep(
            "chirp",
            added_mass_kg,
            f"put {added_mass_kg:g} kg of brass weights on cart 1 (the ECP-210's four 500 g "
            "weights make 2 kg) and give their mass as --added-mass-kg; take them off again "
            "after this run, before any closed loop (the fitted m1 is without them)",
        )
    )
    return steps


def experiment_plan(name: str, added_mass_kg: float = 0.0) -> RunPlan:
    """The run of experiment ``name`` with ``added_mass_kg`` on cart 1, as the runtime takes it:
    the experiment's controller, its ``experiment`` record (the definition and the added mass),
    and on the sim board a start at rest with cart 1 in the middle of its gap (the paper's initial
    state has the spring compressed: both carts would break away at once)."""
    definition = experiment(name)
    if not 0.0 <= added_mass_kg < 100.0:
        raise UsageError(f"--added-mass-kg must be in [0, 100) kg, got {added_mass_kg!r}")

    def controller(cfg: RigConfig, request_stop: Callable[[StopReason], None]) -> Controller:
        return ExperimentController(definition, cfg, request_stop)

    record = {
        "name": definition.name,
        "definition": json.dumps(definition.describe()),
        "added_mass_kg": repr(added_mass_kg),
    }
    return RunPlan(
        label=f"identify-{name}",
        controller=controller,
        metadata={"experiment": record},
        reference_refusal="--reference is for the controllers; an experiment runs its own moves",
        sim_x0=(0.0, 0.0, 0.0, 0.0, 0.0),
        sim_added_mass_kg=added_mass_kg,
    )


def experiment(name: str) -> ExperimentDef:
    """The experiment ``name``; :class:`UsageError` naming the known ones otherwise."""
    try:
        return EXPERIMENTS[name]
    except KeyError:
        raise UsageError(
            f"unknown experiment {name!r}; one of {', '.join(EXPERIMENTS)} (ecp-rt identify plan)"
        ) from None


class ExperimentController:
    """Runs an experiment's moves in the control loop (the loop's ``Controller``).

    ``request_stop`` is called once, with a ``request`` stop when the last move is done or a
    ``travel`` stop when the experiment must not go on; from then on the force is 0. The logged
    ``xi`` of each sample is ``(0, cart 1's velocity estimate, move index, 0, 0)``.
    """

    def __init__(
        self,
        definition: ExperimentDef,
        cfg: RigConfig,
        request_stop: Callable[[StopReason], None],
        rate_hz: float | None = None,
    ) -> None:
        self.definition = definition
        self.name = f"identify-{definition.name}"
        self.rate_hz = float(rate_hz if rate_hz is not None else cfg.rate_hz)
        self._request_stop = request_stop
        self._dt = 1.0 / self.rate_hz
        self._alpha = math.exp(-2.0 * math.pi * VELOCITY_FILTER_HZ * self._dt)
        self._limit = min(cfg.force_limit_n, definition.force_range_n)
        self._tmin, self._tmax = cfg.safety.travel_min_m, cfg.safety.travel_max_m
        self.reset()

    def reset(self) -> None:
        """Back to the first move, before the first sample."""
        self._index = -1
        self._n = 0
        self._ctx: MoveContext | None = None
        self._last1: float | None = None
        self._v1 = 0.0
        self.stopped: StopReason | None = None

    def _stop(self, kind: StopKind, message: str) -> None:
        if self.stopped is None:
            self.stopped = StopReason(kind, message)
            self._request_stop(self.stopped)

    def _check_room(self, y1: float) -> bool:
        below, above = self.definition.reach_m()
        lo, hi = self._tmin + TRAVEL_MARGIN_M, self._tmax - TRAVEL_MARGIN_M
        if y1 - below < lo or y1 + above > hi:
            self._stop(
                StopKind.TRAVEL,
                f"experiment {self.definition.name!r} would leave the travel: cart 1 at "
                f"{y1:+.4f} m needs {below * 1e3:.0f} mm below and {above * 1e3:.0f} mm above it, "
                f"within [{lo:+.3f}, {hi:+.3f}] m (the travel less a {TRAVEL_MARGIN_M * 1e3:.0f} "
                "mm margin); nothing was moved. Bring the carts toward the middle of the travel "
                "first.",
            )
            return False
        return True

    def set_reference(self, reference: Path | None) -> None:
        """Refused: an experiment moves cart 1 through its own moves, never along a reference."""
        if reference is not None:
            raise UsageError(
                f"experiment {self.definition.name!r} runs its own moves; it takes no reference"
            )

    def reference_offset(self) -> float:
        """0: an experiment has no reference."""
        return 0.0

    def _output(self, tau: float) -> ControlOutput:
        return ControlOutput(tau, tau, tau, 0.0, (0.0, self._v1, float(self._index), 0.0, 0.0))

    def step(self, y1: float, y2: float) -> ControlOutput:
        """The force of the current move; advances to the next move when one is done."""
        if self._last1 is not None:
            raw = (y1 - self._last1) / self._dt
            self._v1 = self._alpha * self._v1 + (1.0 - self._alpha) * raw
        self._last1 = y1
        if self.stopped is not None:
            return self._output(0.0)
        if self._index < 0 and not self._check_room(y1):
            return self._output(0.0)
        margin = 0.5 * TRAVEL_MARGIN_M
        for cart, y in ((1, y1), (2, y2)):
            if not self._tmin + margin <= y <= self._tmax - margin:
                self._stop(
                    StopKind.TRAVEL,
                    f"experiment {self.definition.name!r} stopped: cart {cart} at {y:+.4f} m came "
                    f"within {margin * 1e3:.0f} mm of the travel limits "
                    f"[{self._tmin:+.3f}, {self._tmax:+.3f}] m",
                )
                return self._output(0.0)
        moves = self.definition.moves
        while True:
            if self._ctx is None:
                self._index += 1
                if self._index >= len(moves):
                    self._stop(StopKind.REQUEST, f"experiment {self.definition.name!r} finished")
                    return self._output(0.0)
                self._n = 0
                self._ctx = MoveContext(0.0, y1, y2, self._v1, y1, y2)
            ctx = self._ctx
            ctx.t, ctx.y1, ctx.y2, ctx.v1 = self._n * self._dt, y1, y2, self._v1
            f = moves[self._index].force(ctx)
            if f is not None:
                break
            self._ctx = None  # this move is done: the next begins on this very sample
        self._n += 1
        lim = self._limit
        tau = lim if f > lim else -lim if f < -lim else f
        return self._output(tau)
