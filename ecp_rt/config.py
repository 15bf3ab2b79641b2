"""Rig configuration: one TOML file with every plant, design, controller and loop parameter.

The packaged ``data/default_rig.toml`` holds the defaults; a user file is merged over it key by
key, so it only needs the keys it changes. Every key is validated against ``SCHEMA``: an unknown
key, a wrong type or a value out of range raises :class:`ConfigError` naming the key and the file.
"""

from __future__ import annotations

import copy
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from ecp_rt.errors import ConfigError

DEFAULT_CONFIG_NAME = "default_rig.toml"

Check = Callable[[Any], str | None]


def _positive(v: Any) -> str | None:
    return None if v > 0 else "must be > 0"


def _nonnegative(v: Any) -> str | None:
    return None if v >= 0 else "must be >= 0"


def _one_of(*choices: str) -> Check:
    def check(v: Any) -> str | None:
        return None if v in choices else f"must be one of {', '.join(repr(c) for c in choices)}"

    return check


def _coupling(v: Any) -> str | None:
    if isinstance(v, str):
        return _one_of("engaged", "contact", "tangent")(v)
    return None if v > 0 else "must be 'engaged', 'contact', 'tangent' or a stiffness > 0 in N/m"


def _length(n: int) -> Check:
    def check(v: Any) -> str | None:
        return None if len(v) == n else f"must have {n} elements"

    return check


def _positive_list(v: Any) -> str | None:
    return None if all(x > 0 for x in v) else "all elements must be > 0"


def _fraction(v: Any) -> str | None:
    return None if -1 < v < 1 else "must be in (-1, 1) (a fraction)"


def _static_ratio(v: Any) -> str | None:
    return None if v >= 1 else "must be >= 1 (the static level over the Coulomb level; 1: none)"


@dataclass(frozen=True)
class Key:
    """Schema entry of one configuration key: accepted kinds, checks, and whether it may be
    absent."""

    kind: str  # "float", "int", "str", "bool", "floats", "float|str"
    checks: tuple[Check, ...] = ()
    optional: bool = False


F, INT, S = "float", "int", "str"

SCHEMA: dict[str, dict[str, Key]] = {
    "plant": {
        "m1": Key(F, (_positive,)),
        "m2": Key(F, (_positive,)),
        "sigma01": Key(F, (_nonnegative,)),
        "sigma02": Key(F, (_nonnegative,)),
        "fc1": Key(F, (_nonnegative,)),
        "fc2": Key(F, (_nonnegative,)),
        "k": Key(F, (_positive,)),
        "c": Key(F, (_positive,)),
        "ab": Key(F),  # either sign (the encoder zero's pose); qdi's travel check bounds it
        "force_scale": Key(F, (_positive,)),
        # the rig's other physics (docs/simulation.md): each exact at its default
        "fc_asym1": Key(F, (_fraction,)),
        "fc_asym2": Key(F, (_fraction,)),
        "fs_ratio1": Key(F, (_static_ratio,)),
        "fs_ratio2": Key(F, (_static_ratio,)),
        "stribeck_v1": Key(F, (_positive,)),
        "stribeck_v2": Key(F, (_positive,)),
        "amp_lag_s": Key(F, (_nonnegative,)),
        "ripple": Key(F, (_fraction,)),
        "ripple_period_m": Key(F, (_positive,)),
        "ripple_phase_rad": Key(F),
    },
    "simulation": {
        "backlash_model": Key(S, (_one_of("deadzone", "smooth"),)),
        "friction_model": Key(S, (_one_of("coulomb", "dahl"),)),
        "dahl_sigma1": Key("floats", (_length(2), _positive_list)),
        "noise_std_m": Key(F, (_nonnegative,)),
        "noise_seed": Key(INT, (_nonnegative,)),
        "substeps": Key(INT, (_positive,)),
    },
    "encoder": {"counts_per_m": Key(F, (_positive,))},
    "actuator": {"force_limit_n": Key(F, (_positive,))},
    "setpoint": {"qdo": Key(F)},
    "initial": {"x0": Key("floats", (_length(5),))},
    "design": {
        "coupling": Key("float|str", (_coupling,)),
        "smooth_backlash": Key(S, (_one_of("paper", "matched"),)),
        "rho": Key(F, (_positive,)),
        "noise_level_m": Key(F, (_positive,)),
        "disturbance_level_n": Key(F, (_positive,)),
        "epsilon": Key(F, (_nonnegative,)),
        "gamma_factor": Key(
            F, (lambda v: None if v > 1 else "must be > 1 (a factor of gamma_min)",)
        ),
        "gamma": Key(F, (_positive,), optional=True),
        "bisection_rel_tol": Key(F, (lambda v: None if 0 < v < 0.1 else "must be in (0, 0.1)",)),
    },
    "controller": {
        "lambda1": Key(F),
        "lambda2": Key(F),
        "lambda3": Key(F),
        "filter_backlash": Key(S, (_one_of("deadzone", "smooth"),)),
        "filter_friction_scale": Key(F, (_nonnegative,)),
        "filter_friction_law": Key(S, (_one_of("coulomb", "stiction"),)),
        "integral": Key(S, (_one_of("filter", "measured"),)),
        "filter_init": Key(S, (_one_of("zero", "measurement"),)),
        "cart1_setpoint": Key(S, (_one_of("centre", "contact"),)),
        "contact_hysteresis_m": Key(F, (_nonnegative,)),
        "contact_fraction": Key(
            F, (lambda v: None if 0 < v <= 1 else "must be in (0, 1] (a fraction of c/2)",)
        ),
        "contact_crossing_s": Key(F, (_nonnegative,)),
        "contact_learn_edges": Key("bool"),
        "setpoint_ramp_s": Key(F, (_nonnegative,)),
        "integral_deadband_m": Key(F, (_nonnegative,)),
        "integral_reset_on_crossing": Key("bool"),
    },
    "pi": {"kp": Key(F), "ki": Key(F)},
    "pid": {
        "kp": Key(F, (_nonnegative,)),
        "ki": Key(F, (_nonnegative,)),
        "kd": Key(F, (_nonnegative,)),
        "velocity_filter_hz": Key(F, (_positive,)),
    },
    "loop": {
        "rate_hz": Key(F, (_positive,)),
        "max_consecutive_overruns": Key(INT, (_positive,)),
        "sched_fifo_priority": Key(INT, (lambda v: None if 0 <= v <= 99 else "must be in 0..99",)),
        "cpu_affinity": Key(INT, (lambda v: None if v >= -1 else "must be a CPU index or -1",)),
        "lock_memory": Key("bool"),
        "cpu_dma_latency_us": Key(
            INT, (lambda v: None if v >= -1 else "must be >= 0 us, or -1 to leave it",)
        ),
        "enable_grace_s": Key(F, (_positive,)),
        "gil_switch_interval_us": Key(
            F, (lambda v: None if 0 <= v <= 5000 else "must be in 0..5000 us",)
        ),
    },
    "safety": {
        "travel_min_m": Key(F),
        "travel_max_m": Key(F),
        "max_step_m": Key(F, (_positive,)),
    },
    "board": {
        "serial_port": Key(S),
        "serial_baudrate": Key(INT, (_positive,)),
        "can_interface": Key(S),
        "can_channel": Key(S),
        "can_bitrate": Key(INT, (_positive,)),
        "slcan_sleep_after_open_s": Key(F, (_nonnegative,)),
        "watchdog_timeout_s": Key(F, (_positive,)),
        "link_timeout_s": Key(F, (_positive,)),
    },
}


# : The unit of every numeric key ("1" for a pure number; a list key gives one unit per element).
# The paper's controller structure, as an overlay on the defaults: cart 1's set point at the centre
# of the gap (eq 32), the whole initial error at once, an integral that always integrates, the
# filter's friction at the configured levels (eq 39), and the design for the paper's 0.2 N
# disturbance. The defaults differ in these keys only (docs/design.md
# section 8); `ecp-rt report` compares the two.
PAPER_STRUCTURE: dict[str, dict[str, object]] = {
    "controller": {
        "cart1_setpoint": "centre",
        "setpoint_ramp_s": 0.0,
        "integral_deadband_m": 0.0,
        "integral_reset_on_crossing": False,
        "filter_friction_scale": 1.0,
    },
    "design": {"disturbance_level_n": 0.2},
}

UNITS: dict[str, str | tuple[str, ...]] = {
    "plant.m1": "kg",
    "plant.m2": "kg",
    "plant.sigma01": "N s/m",
    "plant.sigma02": "N s/m",
    "plant.fc1": "N",
    "plant.fc2": "N",
    "plant.k": "N/m",
    "plant.c": "m",
    "plant.ab": "m",
    "plant.force_scale": "1",
    "plant.fc_asym1": "1",
    "plant.fc_asym2": "1",
    "plant.fs_ratio1": "1",
    "plant.fs_ratio2": "1",
    "plant.stribeck_v1": "m/s",
    "plant.stribeck_v2": "m/s",
    "plant.amp_lag_s": "s",
    "plant.ripple": "1",
    "plant.ripple_period_m": "m",
    "plant.ripple_phase_rad": "rad",
    "simulation.dahl_sigma1": ("N/m", "N/m"),
    "simulation.noise_std_m": "m",
    "simulation.noise_seed": "1",
    "simulation.substeps": "1",
    "encoder.counts_per_m": "count/m",
    "actuator.force_limit_n": "N",
    "setpoint.qdo": "m",
    "initial.x0": ("m", "m/s", "m s", "m", "m/s"),
    "design.rho": "N/m",
    "design.noise_level_m": "m",
    "design.disturbance_level_n": "N",
    "design.epsilon": "1",
    "design.gamma_factor": "1",
    "design.gamma": "1",
    "design.bisection_rel_tol": "1",
    "controller.lambda1": "kg/s^3",
    "controller.lambda2": "kg/s^2",
    "controller.lambda3": "kg/s",
    "controller.filter_friction_scale": "1",
    "controller.contact_hysteresis_m": "m",
    "controller.contact_fraction": "1",
    "controller.contact_crossing_s": "s",
    "controller.setpoint_ramp_s": "s",
    "controller.integral_deadband_m": "m",
    "pi.kp": "N/m",
    "pi.ki": "N/(m s)",
    "pid.kp": "N/m",
    "pid.ki": "N/(m s)",
    "pid.kd": "N s/m",
    "pid.velocity_filter_hz": "Hz",
    "loop.rate_hz": "Hz",
    "loop.max_consecutive_overruns": "1",
    "loop.sched_fifo_priority": "1",
    "loop.cpu_affinity": "1",
    "loop.cpu_dma_latency_us": "us",
    "loop.enable_grace_s": "s",
    "loop.gil_switch_interval_us": "us",
    "safety.travel_min_m": "m",
    "safety.travel_max_m": "m",
    "safety.max_step_m": "m",
    "board.serial_baudrate": "baud",
    "board.can_bitrate": "bit/s",
    "board.slcan_sleep_after_open_s": "s",
    "board.watchdog_timeout_s": "s",
    "board.link_timeout_s": "s",
}


def unit_of(section: str, name: str, index: int | None = None) -> str:
    """The unit of ``section.name`` (of its element ``index`` for a list key)."""
    unit = UNITS[f"{section}.{name}"]
    if isinstance(unit, tuple):
        return unit[index if index is not None else 0]
    return unit


@dataclass(frozen=True)
class PlantParams:
    """``[plant]``: physical parameters of the two-cart plant (eq 28), SI units; the keys after
    ``force_scale`` are the rig's other physics (docs/simulation.md), each exact at its default."""

    m1: float
    m2: float
    sigma01: float
    sigma02: float
    fc1: float
    fc2: float
    k: float
    c: float
    ab: float
    force_scale: float
    fc_asym1: float
    fc_asym2: float
    fs_ratio1: float
    fs_ratio2: float
    stribeck_v1: float
    stribeck_v2: float
    amp_lag_s: float
    ripple: float
    ripple_period_m: float
    ripple_phase_rad: float


@dataclass(frozen=True)
class SimulationSection:
    """``[simulation]``: the simulated plant's models and integration."""

    backlash_model: str
    friction_model: str
    dahl_sigma1: tuple[float, float]
    noise_std_m: float
    noise_seed: int
    substeps: int


@dataclass(frozen=True)
class EncoderSection:
    """``[encoder]``."""

    counts_per_m: float


@dataclass(frozen=True)
class ActuatorSection:
    """``[actuator]``."""

    force_limit_n: float


@dataclass(frozen=True)
class SetpointSection:
    """``[setpoint]``."""

    qdo: float


@dataclass(frozen=True)
class InitialSection:
    """``[initial]``: the initial state in error coordinates x1..x5 (eq 32)."""

    x0: tuple[float, float, float, float, float]


@dataclass(frozen=True)
class DesignSection:
    """``[design]``: the H-infinity design's model and weights."""

    coupling: float | str
    smooth_backlash: str
    rho: float
    noise_level_m: float
    disturbance_level_n: float
    epsilon: float
    gamma_factor: float
    bisection_rel_tol: float
    gamma: float | None = None


@dataclass(frozen=True)
class ControllerSection:
    """``[controller]``: the regulator gains (eq 36) and the filter's options."""

    lambda1: float
    lambda2: float
    lambda3: float
    filter_backlash: str
    filter_friction_scale: float
    filter_friction_law: str
    integral: str
    filter_init: str
    cart1_setpoint: str
    contact_hysteresis_m: float
    contact_fraction: float
    contact_crossing_s: float
    contact_learn_edges: bool
    setpoint_ramp_s: float
    integral_deadband_m: float
    integral_reset_on_crossing: bool


@dataclass(frozen=True)
class PiSection:
    """``[pi]``: the paper's PI baseline."""

    kp: float
    ki: float


@dataclass(frozen=True)
class PidSection:
    """``[pid]``: the tuned PID baseline on cart 2's measured position."""

    kp: float
    ki: float
    kd: float
    velocity_filter_hz: float


@dataclass(frozen=True)
class LoopSection:
    """``[loop]``: the control loop's rate, overrun policy and real-time settings."""

    rate_hz: float
    max_consecutive_overruns: int
    sched_fifo_priority: int
    cpu_affinity: int
    lock_memory: bool
    cpu_dma_latency_us: int
    enable_grace_s: float
    gil_switch_interval_us: float


@dataclass(frozen=True)
class SafetySection:
    """``[safety]``: travel limits and the encoder-jump limit (the daemon's and, configured, the
    board's)."""

    travel_min_m: float
    travel_max_m: float
    max_step_m: float


@dataclass(frozen=True)
class BoardSection:
    """``[board]``: the interface board's links and timeouts."""

    serial_port: str
    serial_baudrate: int
    can_interface: str
    can_channel: str
    can_bitrate: int
    slcan_sleep_after_open_s: float
    watchdog_timeout_s: float
    link_timeout_s: float


# : The typed view of each section (their fields are the section's keys; tests/test_config.py
# checks it).
SECTION_TYPES: dict[str, type] = {
    "plant": PlantParams,
    "simulation": SimulationSection,
    "encoder": EncoderSection,
    "actuator": ActuatorSection,
    "setpoint": SetpointSection,
    "initial": InitialSection,
    "design": DesignSection,
    "controller": ControllerSection,
    "pi": PiSection,
    "pid": PidSection,
    "loop": LoopSection,
    "safety": SafetySection,
    "board": BoardSection,
}


@dataclass(frozen=True)
class RigConfig:
    """A validated configuration: the merged tables (``data``, as in the TOML) and one typed, frozen
    view per section (``cfg.loop.rate_hz``, ``cfg.board.link_timeout_s``, ...), built once."""

    data: dict[str, dict[str, Any]]
    source: str
    plant: PlantParams = field(init=False)
    simulation: SimulationSection = field(init=False)
    encoder: EncoderSection = field(init=False)
    actuator: ActuatorSection = field(init=False)
    setpoint: SetpointSection = field(init=False)
    initial: InitialSection = field(init=False)
    design: DesignSection = field(init=False)
    controller: ControllerSection = field(init=False)
    pi: PiSection = field(init=False)
    pid: PidSection = field(init=False)
    loop: LoopSection = field(init=False)
    safety: SafetySection = field(init=False)
    board: BoardSection = field(init=False)

    def __post_init__(self) -> None:
        for name, cls in SECTION_TYPES.items():
            values = {k: tuple(v) if isinstance(v, list) else v for k, v in self.data[name].items()}
            object.__setattr__(self, name, cls(**values))

    @property
    def rate_hz(self) -> float:
        """``loop.rate_hz``: the control and sample rate (Hz)."""
        return self.loop.rate_hz

    @property
    def qdo(self) -> float:
        """``setpoint.qdo``: the cart-2 set point (m)."""
        return self.setpoint.qdo

    @property
    def qdi(self) -> float:
        """Cart-1 set point, eq 32: qdi = qdo - (a + b) - c/2."""
        return self.qdo - self.plant.ab - self.plant.c / 2.0

    @property
    def force_limit_n(self) -> float:
        """``actuator.force_limit_n`` (N)."""
        return self.actuator.force_limit_n

    def with_overrides(
        self, overrides: dict[str, dict[str, Any]], source: str = "override"
    ) -> RigConfig:
        """A new validated config with some keys replaced, e.g. ``{"loop": {"rate_hz": 500.0}}``."""
        merged = copy.deepcopy(self.data)
        _merge_checked(merged, overrides, source)
        return _validated(merged, f"{self.source} + {source}")

    def with_added_mass(self, kg: float, source: str = "added mass") -> RigConfig:
        """The rig with ``kg`` of weights on cart 1 (its brass weights): ``plant.m1`` plus ``kg``;
        itself when ``kg`` is 0."""
        if not kg:
            return self
        return self.with_overrides({"plant": {"m1": self.plant.m1 + kg}}, source)


def _kind_ok(kind: str, v: Any) -> bool:
    number = isinstance(v, (int, float)) and not isinstance(v, bool)
    if kind == "float":
        return number
    if kind == "int":
        return isinstance(v, int) and not isinstance(v, bool)
    if kind == "str":
        return isinstance(v, str)
    if kind == "bool":
        return isinstance(v, bool)
    if kind == "floats":
        return isinstance(v, list) and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in v
        )
    if kind == "float|str":
        return number or isinstance(v, str)
    raise AssertionError(kind)


def _merge_checked(base: dict[str, dict[str, Any]], update: dict[str, Any], source: str) -> None:
    for table, values in update.items():
        if table not in SCHEMA:
            raise ConfigError(
                f"unknown section [{table}]; known: {', '.join(SCHEMA)}", key=table, source=source
            )
        if not isinstance(values, dict):
            raise ConfigError("must be a table", key=table, source=source)
        for name, value in values.items():
            if name not in SCHEMA[table]:
                known = ", ".join(SCHEMA[table])
                raise ConfigError(
                    f"unknown key; [{table}] knows: {known}", key=f"{table}.{name}", source=source
                )
            base.setdefault(table, {})[name] = value


def _validated(data: dict[str, dict[str, Any]], source: str) -> RigConfig:
    for table, keys in SCHEMA.items():
        values = data.get(table, {})
        for name, key in keys.items():
            dotted = f"{table}.{name}"
            if name not in values:
                if key.optional:
                    continue
                raise ConfigError("missing", key=dotted, source=source)
            v = values[name]
            if not _kind_ok(key.kind, v):
                raise ConfigError(
                    f"has the wrong type ({type(v).__name__}); expected {key.kind}",
                    key=dotted,
                    source=source,
                )
            numbers = v if isinstance(v, list) else [v] if not isinstance(v, str) else []
            if any(not math.isfinite(x) for x in numbers):
                raise ConfigError("must be finite", key=dotted, source=source)
            if key.kind == "float" or (key.kind == "float|str" and not isinstance(v, str)):
                values[name] = float(v)
            elif key.kind == "floats":
                values[name] = [float(x) for x in v]
            for check in key.checks:
                problem = check(values[name])
                if problem:
                    raise ConfigError(f"= {v!r} {problem}", key=dotted, source=source)
    cfg = RigConfig(data=data, source=source)
    _check_positions(cfg)
    _check_friction_model(cfg)
    return cfg


def _check_positions(cfg: RigConfig) -> None:
    """Cross-key checks: the travel range is a range, and the set points and the simulated carts'
    initial positions lie inside it (a run that starts outside travel would only stop at once)."""
    lo, hi = cfg.safety.travel_min_m, cfg.safety.travel_max_m
    if not lo < hi:
        raise ConfigError(
            f"= {lo:g} m must be below safety.travel_max_m = {hi:g} m",
            key="safety.travel_min_m",
            source=cfg.source,
        )
    x1, _, _, x4, _ = cfg.initial.x0
    positions = (
        ("setpoint.qdo", cfg.qdo, "the cart-2 set point"),
        (
            "setpoint.qdo",
            cfg.qdi,
            "the cart-1 set point qdi = qdo - plant.ab - plant.c/2 (eq 32)",
        ),
        ("initial.x0", x1 + cfg.qdi, "cart 1's initial position x0[0] + qdi"),
        ("initial.x0", x4 + cfg.qdo, "cart 2's initial position x0[3] + qdo"),
    )
    for key, position, what in positions:
        if not lo <= position <= hi:
            raise ConfigError(
                f"puts {what} at {position:g} m, outside the travel range "
                f"[{lo:g}, {hi:g}] m (safety.travel_min_m, safety.travel_max_m)",
                key=key,
                source=cfg.source,
            )


def _check_friction_model(cfg: RigConfig) -> None:
    """Stribeck friction and direction-dependent Coulomb levels are laws of the Coulomb model
    (docs/simulation.md); the Dahl model of eq 9/10 has one level and no static one."""
    if cfg.simulation.friction_model == "coulomb":
        return
    p = cfg.plant
    for key, value, default, law in (
        ("fs_ratio1", p.fs_ratio1, 1.0, "Stribeck friction"),
        ("fs_ratio2", p.fs_ratio2, 1.0, "Stribeck friction"),
        ("fc_asym1", p.fc_asym1, 0.0, "a direction-dependent Coulomb level"),
        ("fc_asym2", p.fc_asym2, 0.0, "a direction-dependent Coulomb level"),
    ):
        if value != default:
            raise ConfigError(
                f"= {value:g} asks for {law}, a law of the Coulomb model, not defined with "
                f"simulation.friction_model = {cfg.simulation.friction_model!r} (eq 9/10): set "
                f"plant.{key} = {default:g} or simulation.friction_model = 'coulomb'",
                key=f"plant.{key}",
                source=cfg.source,
            )


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError("file not found", source=str(path)) from None
    except IsADirectoryError:
        raise ConfigError("is a directory, not a TOML file", source=str(path)) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", source=str(path)) from None
    except OSError as exc:
        raise ConfigError(f"cannot be read: {exc.strerror}", source=str(path)) from None


def default_config_text() -> str:
    """The packaged default configuration, as text (for `ecp-rt config --defaults`)."""
    return resources.files("ecp_rt.data").joinpath(DEFAULT_CONFIG_NAME).read_text(encoding="utf-8")


def load_config(path: str | Path | None = None) -> RigConfig:
    """Load the defaults, merge ``path`` over them (if given), validate, and return the result."""
    data = tomllib.loads(default_config_text())
    source = "defaults"
    if path is not None:
        path = Path(path)
        _merge_checked(data, _read_toml(path), str(path))
        source = str(path)
    return _validated(data, source)


def config_from_dict(data: dict[str, Any], source: str = "<dict>") -> RigConfig:
    """Validate a complete configuration given as nested dicts (e.g. one read back from a log)."""
    merged = tomllib.loads(default_config_text())
    _merge_checked(merged, data, source)
    return _validated(merged, source)
