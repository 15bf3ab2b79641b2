"""What a run log holds of the run besides its samples, and building a controller from it.

The daemon writes the merged configuration (:func:`config_metadata`) and everything needed to
rebuild its controller exactly (:func:`design_metadata`: the H-infinity design and the discretized
filter it stepped on) as MCAP metadata records; replay reads them back (:func:`logged_config`,
:func:`design_from_log`, :func:`coefficients_from_log`). :func:`build_controller` is the one place a
controller is built, for the daemon and for replay alike, so the same inputs step bit-identically.
"""

from __future__ import annotations

import json

import numpy as np

from ecp_rt.config import RigConfig, config_from_dict
from ecp_rt.control.controllers import Controller, FilterCoefficients, HinfController
from ecp_rt.control.registry import CONTROLLERS, canonical_name, make_controller, uses_design
from ecp_rt.control.trajectory import Trajectory, reference_from_spec
from ecp_rt.design.hinf import HinfDesign, design_from_config, design_model
from ecp_rt.errors import DesignError, LogError, UsageError
from ecp_rt.log.reader import LogReader, decode_array
from ecp_rt.log.writer import encode_array

__all__ = [
    "build_controller",
    "coefficients_from_log",
    "config_metadata",
    "design_from_log",
    "design_metadata",
    "logged_config",
]

_MATRICES = ("A", "B1", "B2", "C1", "C2", "D12", "D21")


def config_metadata(cfg: RigConfig) -> dict[str, str]:
    """The ``config`` metadata record: the whole merged configuration (JSON) and where it came
    from."""
    return {"json": json.dumps(cfg.data, sort_keys=True), "source": cfg.source}


def build_controller(
    name: str,
    cfg: RigConfig,
    design: HinfDesign | None = None,
    coefficients: FilterCoefficients | None = None,
) -> tuple[Controller, HinfDesign | None]:
    """The controller ``name`` at ``cfg.rate_hz`` and the H-infinity design behind it (None for PI).

    The one place controllers are built, for the daemon and for replay: with the same ``cfg``,
    ``design`` and ``coefficients`` the result steps bit-identically. The design is computed from
    ``cfg`` if not given, and the filter discretized from it unless ``coefficients`` (from a log)
    are.
    """
    if canonical_name(name) not in CONTROLLERS:
        raise UsageError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")
    if not uses_design(name):
        return make_controller(name, cfg, rate_hz=cfg.rate_hz), None
    if design is None:
        design = design_from_config(cfg)
    controller = make_controller(name, cfg, design, rate_hz=cfg.rate_hz, coefficients=coefficients)
    return controller, design


def design_metadata(
    controller: Controller,
    cfg: RigConfig,
    design: HinfDesign | None,
    reference: Trajectory | None = None,
) -> dict[str, str]:
    """The ``design`` metadata record: everything replay needs to rebuild the controller exactly.

    For the H-infinity controllers this includes the discretized filter the run stepped on
    (``Phi``, ``Gamma``, ``GammaL``, ``K_total`` at ``filter_rate_hz``), so that replay does not
    depend on recomputing a matrix exponential bit for bit. ``reference`` is the trajectory the
    controller followed from its start (its spec as JSON; empty: none).
    """
    meta = {
        "controller": controller.name,
        "reference": "" if reference is None else json.dumps(reference.spec()),
    }
    if design is None or not isinstance(controller, HinfController):
        meta.update({"kp": encode_array(cfg.pi.kp), "ki": encode_array(cfg.pi.ki)})
        return meta
    m = design.model
    meta.update(
        {
            "gamma": encode_array(design.gamma),
            "gamma_min": encode_array(design.gamma_min),
            "gamma_min_unperturbed": encode_array(design.gamma_min_unperturbed),
            "epsilon": encode_array(design.epsilon),
            "P": encode_array(design.P),
            "Z": encode_array(design.Z),
            "K": encode_array(design.K),
            "L": encode_array(design.L),
            "residual_P": encode_array(design.residual_P),
            "residual_Z": encode_array(design.residual_Z),
            "checks": json.dumps(design.checks),
            "coupling_choice": m.coupling_choice,
            "coupling_stiffness_n_per_m": encode_array(m.coupling_stiffness),
            "noise_level_m": encode_array(m.noise_level_m),
            "disturbance_level_n": encode_array(m.disturbance_level_n),
            "rho": encode_array(m.rho),
        }
    )
    for mat in ("A", "B1", "B2", "C1", "C2", "D12", "D21"):
        meta[mat] = encode_array(getattr(m, mat))
    c = controller.coefficients
    meta["filter_rate_hz"] = encode_array(c.rate_hz)
    for mat in ("Phi", "Gamma", "GammaL", "K_total"):
        meta[mat] = encode_array(getattr(c, mat))
    return meta


def reference_from_log(meta: dict[str, str], where: str = "log") -> Trajectory | None:
    """The reference trajectory a run followed from its start (its ``design`` record), or None."""
    text = meta.get("reference", "")
    if not text:
        return None
    try:
        return reference_from_spec(json.loads(text))
    except (json.JSONDecodeError, UsageError, TypeError, AttributeError) as e:
        raise LogError(f"{where}: the logged reference cannot be read ({e})") from None


def logged_config(reader: LogReader) -> RigConfig:
    """The merged configuration the run used (its ``config`` metadata record)."""
    meta = reader.metadata().get("config")
    if meta is None or "json" not in meta:
        raise reader.lacks("'config' metadata record", "it was not written by `ecp-rt run`")
    try:
        data = json.loads(meta["json"])
    except json.JSONDecodeError as e:
        raise LogError(f"{reader.path}: the logged config is not valid JSON ({e})") from None
    return config_from_dict(data, source=f"{reader.path} (logged config)")


def design_from_log(meta: dict[str, str], cfg: RigConfig, where: str = "log") -> HinfDesign:
    """The H-infinity design of a run, rebuilt from its ``design`` metadata and its config.

    The design model (A, B1, ...) is recomputed from ``cfg`` and must equal the logged matrices
    exactly; P, Z, gamma come from the log. Raises :class:`LogError` if anything is missing or
    differs.
    """
    try:
        model = design_model(cfg.plant, cfg.design, cfg.controller)
        for name in _MATRICES:
            logged = decode_array(meta[name])
            mine = getattr(model, name)
            if logged.shape != mine.shape or not np.array_equal(logged, mine):
                raise LogError(
                    f"{where}: the design model recomputed from the logged config differs from the "
                    "logged one "
                    f"(matrix {name}): the log was written by an incompatible version of ecp-rt"
                )
        design = HinfDesign(
            model=model,
            gamma=float(json.loads(meta["gamma"])),
            gamma_min=float(json.loads(meta["gamma_min"])),
            epsilon=float(json.loads(meta["epsilon"])),
            P=decode_array(meta["P"]),
            Z=decode_array(meta["Z"]),
            residual_P=float(json.loads(meta["residual_P"])),
            residual_Z=float(json.loads(meta["residual_Z"])),
            gamma_min_unperturbed=float(json.loads(meta["gamma_min_unperturbed"])),
            checks=json.loads(meta["checks"]),
        )
    except KeyError as e:
        raise LogError(f"{where}: the logged design lacks {e.args[0]!r}") from None
    except (ValueError, TypeError) as e:
        raise LogError(f"{where}: the logged design is damaged ({e})") from None
    if not np.array_equal(design.K, decode_array(meta["K"])):
        raise LogError(f"{where}: K = B2'P recomputed from the logged P differs from the logged K")
    return design


def coefficients_from_log(meta: dict[str, str], where: str = "log") -> FilterCoefficients | None:
    """The discretized filter a run stepped on, from its ``design`` metadata; None for a log
    written before ecp-rt logged it. Raises :class:`LogError` if it is there but damaged."""
    if "Phi" not in meta:
        return None
    try:
        coeffs = FilterCoefficients(
            rate_hz=float(decode_array(meta["filter_rate_hz"])),
            **{name: decode_array(meta[name]) for name in ("Phi", "Gamma", "GammaL", "K_total")},
        )
        coeffs.check(f"{where}: logged filter")
    except KeyError as e:
        raise LogError(f"{where}: the logged filter lacks {e.args[0]!r}") from None
    except (ValueError, TypeError, DesignError) as e:
        raise LogError(f"{where}: the logged filter is damaged ({e})") from None
    return coeffs
