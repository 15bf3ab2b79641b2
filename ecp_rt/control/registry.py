"""The controllers by name: the one place that maps a controller's CLI name to its construction
(the daemon, the service, replay, sweeps and the studies all build their controllers here).

The names are cheap to import (the command line's choices, ``ecp-rt ctl``); the controllers and
the design, with numpy and scipy, load when one is built."""

from __future__ import annotations

from typing import TYPE_CHECKING

from ecp_rt.config import RigConfig
from ecp_rt.errors import UsageError

if TYPE_CHECKING:
    from ecp_rt.control.controllers import Controller, FilterCoefficients
    from ecp_rt.design.hinf import HinfDesign

CONTROLLERS = ("hinf", "hinf-nominal", "pid", "pi-paper")
HINF_CONTROLLERS = ("hinf", "hinf-nominal")  # the ones built from an H-infinity design
_OLD_NAMES = {"pi": "pi-paper"}  # as logs written before the rename name them


def make_controller(
    name: str,
    cfg: RigConfig,
    design: HinfDesign | None = None,
    rate_hz: float | None = None,
    coefficients: FilterCoefficients | None = None,
) -> Controller:
    """A controller by its CLI name; the H-infinity ones reuse ``design`` (and a logged
    discretization, ``coefficients``) when given."""
    from ecp_rt.control.controllers import HinfController, PIController, PIDController
    from ecp_rt.design.hinf import design_from_config

    name = canonical_name(name)
    if name == "pi-paper":
        return PIController(cfg, rate_hz=rate_hz)
    if name == "pid":
        return PIDController(cfg, rate_hz=rate_hz)
    if name in ("hinf", "hinf-nominal"):
        design = design or design_from_config(cfg)
        return HinfController(
            design,
            cfg,
            nonlinear_terms=(name == "hinf"),
            rate_hz=rate_hz,
            coefficients=coefficients,
        )
    raise UsageError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")


def canonical_name(name: str) -> str:
    """The controller's current name (``pi`` in older logs is ``pi-paper``)."""
    return _OLD_NAMES.get(name, name)


def uses_design(name: str) -> bool:
    """Whether the named controller is built from an H-infinity design."""
    return canonical_name(name) in HINF_CONTROLLERS
