"""What a run drives when it is not a named controller: a plan the runtime takes without knowing
where it comes from (identification builds its experiments' plans)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

from ecp_rt.config import RigConfig
from ecp_rt.control.controllers import Controller
from ecp_rt.runtime.stop import StopReason


@dataclass(frozen=True)
class RunPlan:
    """A run that drives something other than a named controller: an identification experiment
    (:func:`ecp_rt.ident.experiments.experiment_plan` builds its plan; the runtime knows only
    this). ``controller`` is called with the configuration and the loop's stop request."""

    label: str  # the run's name in its log (``identify-chirp``), in place of a controller's
    controller: Callable[[RigConfig, Callable[[StopReason], None]], Controller]
    metadata: Mapping[str, Mapping[str, str]]  # records written in place of ``design``
    reference_refusal: str  # why it takes no --reference
    sim_x0: tuple[float, float, float, float, float] | None = None  # the sim board's start
    sim_added_mass_kg: float = 0.0  # the weights on the sim board's cart 1
