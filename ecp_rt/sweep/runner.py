"""One run of a sweep, as a pure function of its :class:`~ecp_rt.sweep.spec.RunSpec`: the same spec
gives the same row in this process, in a worker process or on a cluster worker."""

from __future__ import annotations

import json
import math
import time
from functools import lru_cache
from typing import Any

import numpy as np

from ecp_rt.config import RigConfig, config_from_dict
from ecp_rt.control.controllers import Controller
from ecp_rt.control.registry import make_controller
from ecp_rt.design.hinf import HinfDesign, design_from_config
from ecp_rt.studies.scenarios import simulate
from ecp_rt.sweep.metrics import RunMetrics, run_metrics
from ecp_rt.sweep.spec import RunSpec, controller_config, rig_config


@lru_cache(maxsize=32)
def _design(config_json: str) -> HinfDesign:
    """The H-infinity design of a controller configuration, once per process (every run of a
    sweep with the same controller settings shares it)."""
    return design_from_config(config_from_dict(json.loads(config_json), "sweep controller"))


def build_controller(name: str, cfg: RigConfig) -> Controller:
    """The named controller for ``cfg``; H-infinity designs are cached per process."""
    design = None
    if name.startswith("hinf"):
        design = _design(json.dumps(cfg.data, sort_keys=True))
    return make_controller(name, cfg, design)


def run_one(spec: RunSpec) -> dict[str, Any]:
    """The row of one run: its identity, the rig's values, the metrics, or the error that ended it
    (a failed run is a row, never an exception)."""
    row: dict[str, Any] = {
        "run_id": spec.run_id,
        "rig_id": spec.rig_id,
        "controller": spec.controller,
        "scenario": spec.scenario,
        "noise_seed": spec.noise_seed,
        **dict(spec.rig),
        "error": None,
        "wall_s": math.nan,
    }
    t0 = time.perf_counter()
    try:
        rig = (*spec.rig, ("simulation.noise_seed", float(spec.noise_seed)))
        plant_cfg = rig_config(spec.nominal, rig)
        believed = controller_config(spec.nominal, spec.rig, spec.design_from)
        controller = build_controller(spec.controller, believed)
        t, x4, force = simulate(
            plant_cfg, controller, spec.scenario, spec.duration_s, believed.plant.force_scale
        )
        if not (np.all(np.isfinite(x4)) and np.all(np.isfinite(force))):
            raise FloatingPointError("the run produced a non-finite error or force")
        metrics: RunMetrics | None = run_metrics(t, x4, force, band_m=spec.band_m)
    except Exception as e:  # a failed run is reported in its row
        row["error"] = f"{type(e).__name__}: {e}"
        metrics = None
    row["wall_s"] = time.perf_counter() - t0
    row.update(metrics.as_dict() if metrics is not None else dict.fromkeys(METRIC_NAMES))
    return row


METRIC_NAMES = tuple(RunMetrics.__dataclass_fields__)
