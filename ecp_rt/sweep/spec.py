"""A sweep: which rigs, controllers and scenarios to run, read from a TOML file or flags.

::

    [sweep]
    rigs = 1000                 # Monte Carlo rigs, each drawing every [vary] key (default 1)
    seed = 2026                 # every draw derives from it: the same file, the same rigs anywhere
    duration_s = 20.0           # s per run
    controllers = ["hinf", "hinf-nominal"]
    scenarios = ["unperturbed", "perturbed"]
    band_m = 5e-4               # the settling band (m)
    config = "my_rig.toml"      # the nominal configuration (default: the built-in one)
    design_from = "nominal"     # or "rig": each rig's controllers told its identifiable values

    [vary]                      # Monte Carlo: each rig draws each key independently
    "plant.fc1" = {scale = [0.5, 1.5]}              # a factor of the nominal value, uniform
    "plant.c" = {log_scale = [0.5, 2.0]}            # a factor, log-uniform
    "simulation.noise_std_m" = {uniform = [0.0, 2e-6]}   # an absolute value, uniform
    "initial.x0[3]" = {uniform = [-0.03, 0.03]}     # one element of a list key

    "start.x4" = {uniform = [-0.04, 0.04]}          # cart 2's initial error qo - qdo (m)
    "start.gap" = {uniform = [-1.0, 1.0]}           # cart 1's initial place in the gap

    [grid]                      # every combination, each with every Monte Carlo rig
    "plant.k" = {scale = [0.7, 1.0, 1.3]}           # factors of the nominal value
    "plant.ab" = {values = [0.004, 0.005]}          # absolute values

``start.x4`` and ``start.gap`` set the initial state of carts at rest: cart 2 at ``qdo + x4``,
cart 1 in the gap at ``gap`` times half the clearance from its centre (-1 and +1 at the contacts;
the paper's start, the spring compressed by c/2, is -2). Keys of ``[plant]``, ``[simulation]``,
``[initial]``, ``[encoder]`` and ``start`` change the simulated rig only: the controllers keep the
nominal configuration's model, as they would on a real rig whose parameters differ from what was
identified. Any other key (``design.rho``, ``controller.lambda1``, ``setpoint.qdo``, ...) changes
the controllers' configuration and the rig's alike. ``design_from = "rig"`` is a perfect
commissioning: each rig's controllers are also told the rig's values of the ``[plant]`` keys an
identification fit estimates (``ecp-rt identify fit``: its plain model's parameters and its
extensions'), as an overlay from a fit without error would. Each rig gets its own encoder-noise
seed. A run is one (rig, controller, scenario).
"""

from __future__ import annotations

import itertools
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ecp_rt.config import SCHEMA, RigConfig, config_from_dict, load_config, unit_of
from ecp_rt.control.registry import CONTROLLERS
from ecp_rt.errors import ConfigError, EcpRtError
from ecp_rt.plant.scenarios import SCENARIOS

RIG_ONLY_SECTIONS = frozenset({"plant", "simulation", "initial", "encoder", "start"})
# pseudo-keys of the initial state of carts at rest: name -> unit
START_KEYS = {"x4": "m", "gap": "1"}
_KEY = re.compile(r"^([a-z_0-9]+)\.([a-z_0-9]+)(?:\[(\d+)\])?$")
_MC_KINDS = ("scale", "log_scale", "uniform")
_GRID_KINDS = ("scale", "values")
_SWEEP_KEYS = {
    "rigs": int,
    "seed": int,
    "duration_s": float,
    "controllers": list,
    "scenarios": list,
    "band_m": float,
    "config": str,
    "design_from": str,
}
DESIGN_FROM = ("nominal", "rig")  # what the controllers are told (module docstring)
# the keys an identification fit estimates (ecp_rt.ident.fit: the plain model's parameters and
# every extension's; tests/test_sweep.py holds the two lists equal): what design_from = "rig"
# tells the controllers
IDENTIFIED_KEYS = frozenset(
    f"plant.{p}"
    for p in (
        *("m1", "m2", "sigma01", "sigma02", "fc1", "fc2", "k", "c", "ab", "force_scale"),
        *("amp_lag_s", "fs_ratio1", "fs_ratio2", "fc_asym1", "fc_asym2", "stribeck_v1"),
    )
)


class SweepError(EcpRtError):
    """A sweep file or flag that cannot be run: an unknown key, an empty range, a value that makes
    a rig invalid."""

    def __init__(self, message: str, *, key: str | None = None, source: str | None = None):
        where = " ".join(part for part in (source and f"{source}:", key) if part)
        super().__init__(f"sweep error: {where} {message}".replace("  ", " ").strip())
        self.key = key


@dataclass(frozen=True)
class ParamKey:
    """A configuration key a sweep varies: ``section.name`` or ``section.name[index]``."""

    section: str
    name: str
    index: int | None = None

    @classmethod
    def parse(cls, text: str, source: str | None = None) -> ParamKey:
        """``"plant.fc1"`` or ``"initial.x0[3]"``, checked against the configuration schema."""
        m = _KEY.match(text)
        if m is None:
            raise SweepError(
                "is not a key like plant.fc1 or initial.x0[3]", key=text, source=source
            )
        section, name, index = m[1], m[2], m[3]
        if section == "start":
            if name not in START_KEYS or index is not None:
                known = ", ".join(f"start.{k}" for k in START_KEYS)
                raise SweepError(f"is not a start key ({known})", key=text, source=source)
            return cls(section, name)
        if section not in SCHEMA or name not in SCHEMA[section]:
            raise SweepError("is not a configuration key", key=text, source=source)
        kind = SCHEMA[section][name].kind
        if index is not None and kind != "floats":
            raise SweepError(f"is not a list ([{section}] {name} is a {kind})", key=text)
        if index is None and kind not in ("float", "int", "float|str"):
            raise SweepError(
                f"cannot be varied as a number ({kind}); vary an element, e.g. {text}[0]",
                key=text,
                source=source,
            )
        return cls(section, name, None if index is None else int(index))

    def __str__(self) -> str:
        suffix = "" if self.index is None else f"[{self.index}]"
        return f"{self.section}.{self.name}{suffix}"

    @property
    def rig_only(self) -> bool:
        """True if the key changes the simulated rig only (module docstring)."""
        return self.section in RIG_ONLY_SECTIONS

    @property
    def unit(self) -> str:
        """The key's unit."""
        if self.section == "start":
            return START_KEYS[self.name]
        return unit_of(self.section, self.name, self.index)

    def nominal(self, cfg: RigConfig) -> float:
        """The key's value in ``cfg``."""
        if self.section == "start":
            x1, _, _, x4, _ = cfg.initial.x0
            return x4 if self.name == "x4" else (x1 - x4) / (0.5 * cfg.plant.c)
        value = cfg.data[self.section][self.name]
        if self.index is not None:
            if self.index >= len(value):
                raise SweepError(f"index out of range ({len(value)} elements)", key=str(self))
            value = value[self.index]
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise SweepError(f"has the non-numeric nominal value {value!r}", key=str(self))
        return float(value)


@dataclass(frozen=True)
class Draw:
    """How one key varies: ``kind`` (``scale``, ``log_scale``, ``uniform`` for Monte Carlo;
    ``scale``, ``values`` for a grid) and its numbers."""

    key: ParamKey
    kind: str
    numbers: tuple[float, ...]

    def value(self, nominal: float, u: float) -> float:
        """The Monte Carlo value for a uniform draw ``u`` in [0, 1)."""
        lo, hi = self.numbers
        if self.kind == "uniform":
            return lo + (hi - lo) * u
        if self.kind == "scale":
            return nominal * (lo + (hi - lo) * u)
        return nominal * math.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * u)

    def grid_values(self, nominal: float) -> list[float]:
        """The grid's values for this key."""
        if self.kind == "scale":
            return [nominal * f for f in self.numbers]
        return list(self.numbers)

    def extremes(self, nominal: float) -> list[float]:
        """The values at the ends of the range (every value of a grid), to check up front."""
        if self.kind in ("uniform", "scale", "log_scale") and len(self.numbers) == 2:
            return [self.value(nominal, 0.0), self.value(nominal, 1.0 - 1e-12)]
        return self.grid_values(nominal)


@dataclass(frozen=True)
class RunSpec:
    """One closed-loop run of a sweep: what :func:`ecp_rt.sweep.runner.run_one` needs, picklable
    (it travels to worker processes and cluster workers)."""

    run_id: int
    rig_id: int
    controller: str
    scenario: str
    duration_s: float
    band_m: float
    nominal: dict[str, dict[str, Any]]  # the nominal configuration's tables
    rig: tuple[tuple[str, float], ...]  # (key, value) the rig differs by, as str(ParamKey)
    noise_seed: int
    design_from: str = "nominal"  # DESIGN_FROM


@dataclass
class Sweep:
    """A parsed sweep (module docstring)."""

    nominal: RigConfig
    rigs: int = 1
    seed: int = 0
    duration_s: float = 20.0
    controllers: tuple[str, ...] = ("hinf",)
    scenarios: tuple[str, ...] = ("unperturbed",)
    band_m: float = 5e-4
    design_from: str = "nominal"
    vary: list[Draw] = field(default_factory=list)
    grid: list[Draw] = field(default_factory=list)
    source: str = "<flags>"

    def varied_keys(self) -> list[str]:
        """Every key the sweep varies, in column order."""
        return [str(d.key) for d in [*self.vary, *self.grid]]

    def rig_values(self) -> list[tuple[tuple[str, float], ...]]:
        """The rigs: for each, the (key, value) pairs it differs by. Reproducible from the seed."""
        grid_axes = [
            [(str(d.key), v) for v in d.grid_values(d.key.nominal(self.nominal))] for d in self.grid
        ]
        combos = list(itertools.product(*grid_axes)) if grid_axes else [()]
        rng = np.random.default_rng(self.seed)
        draws = rng.random((self.rigs, len(self.vary)))
        rigs = []
        for combo in combos:
            for i in range(self.rigs):
                mc = tuple(
                    (str(d.key), d.value(d.key.nominal(self.nominal), float(u)))
                    for d, u in zip(self.vary, draws[i], strict=True)
                )
                rigs.append(tuple(combo) + mc)
        return rigs

    def runs(self) -> list[RunSpec]:
        """Every run: each rig with each controller and scenario."""
        out: list[RunSpec] = []
        for rig_id, rig in enumerate(self.rig_values()):
            for controller in self.controllers:
                for scenario in self.scenarios:
                    out.append(
                        RunSpec(
                            run_id=len(out),
                            rig_id=rig_id,
                            controller=controller,
                            scenario=scenario,
                            duration_s=self.duration_s,
                            band_m=self.band_m,
                            nominal=self.nominal.data,
                            rig=rig,
                            noise_seed=_noise_seed(self.seed, rig_id),
                            design_from=self.design_from,
                        )
                    )
        return out

    def check(self) -> None:
        """Refuse what cannot run: unknown names, empty ranges, values that make a rig invalid
        (each range's ends tried on the nominal configuration)."""
        src = self.source
        if self.rigs < 1:
            raise SweepError(f"rigs = {self.rigs} must be >= 1", key="sweep.rigs", source=src)
        if not self.duration_s > 1.0:
            raise SweepError("must be > 1 s", key="sweep.duration_s", source=src)
        if not self.band_m > 0:
            raise SweepError("must be > 0", key="sweep.band_m", source=src)
        for name in self.controllers:
            if name not in CONTROLLERS:
                raise SweepError(f"unknown controller {name!r}; one of {', '.join(CONTROLLERS)}")
        for name in self.scenarios:
            if name not in SCENARIOS:
                raise SweepError(f"unknown scenario {name!r}; one of {', '.join(SCENARIOS)}")
        if self.design_from not in DESIGN_FROM:
            raise SweepError(
                f"must be one of {', '.join(DESIGN_FROM)}, got {self.design_from!r}",
                key="sweep.design_from",
                source=src,
            )
        if not self.controllers or not self.scenarios:
            raise SweepError("needs at least one controller and one scenario", source=src)
        seen: set[str] = set()
        for d in [*self.vary, *self.grid]:
            if str(d.key) in seen:
                raise SweepError("is varied twice", key=str(d.key), source=src)
            seen.add(str(d.key))
            for v in d.extremes(d.key.nominal(self.nominal)):
                try:
                    rig_config(self.nominal.data, ((str(d.key), v),))
                except ConfigError as e:
                    raise SweepError(
                        f"reaches {v:g}, which the configuration refuses: {e}",
                        key=str(d.key),
                        source=src,
                    ) from None


def _noise_seed(seed: int, rig_id: int) -> int:
    """Rig ``rig_id``'s encoder-noise seed, derived from the sweep's seed (31 bits)."""
    return int(np.random.SeedSequence([seed, rig_id]).generate_state(1)[0]) >> 1


def _numbers(value: Any, key: str, source: str) -> tuple[float, ...]:
    if not isinstance(value, list) or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value
    ):
        raise SweepError("must be a list of finite numbers", key=key, source=source)
    return tuple(float(v) for v in value)


def parse_draw(key_text: str, value: Any, *, grid: bool, source: str) -> Draw:
    """One ``[vary]`` or ``[grid]`` entry, e.g. ``{scale = [0.5, 1.5]}``."""
    key = ParamKey.parse(key_text, source)
    kinds = _GRID_KINDS if grid else _MC_KINDS
    if not isinstance(value, dict) or len(value) != 1 or next(iter(value)) not in kinds:
        forms = " or ".join(f"{{{k} = [...]}}" for k in kinds)
        raise SweepError(f"must be {forms}", key=key_text, source=source)
    kind, raw = next(iter(value.items()))
    numbers = _numbers(raw, key_text, source)
    if grid:
        if not numbers:
            raise SweepError("is an empty grid", key=key_text, source=source)
    else:
        if len(numbers) != 2:
            raise SweepError("needs [low, high]", key=key_text, source=source)
        lo, hi = numbers
        if not lo < hi:
            raise SweepError(f"is an empty range [{lo:g}, {hi:g}]", key=key_text, source=source)
        if kind == "log_scale" and not lo > 0:
            raise SweepError("log_scale factors must be > 0", key=key_text, source=source)
    return Draw(key, kind, numbers)


def parse_flag(text: str, *, grid: bool) -> Draw:
    """``--vary plant.fc1=scale:0.5:1.5`` or ``--grid plant.k=scale:0.7,1,1.3``."""
    key, sep, rest = text.partition("=")
    kind, sep2, nums = rest.partition(":")
    if not (sep and sep2):
        form = "KEY=KIND:1,2,3" if grid else "KEY=KIND:LOW:HIGH"
        raise SweepError(f"must look like {form}", key=text, source="flag")
    parts = nums.split("," if grid else ":")
    try:
        numbers = [float(p) for p in parts if p.strip()]
    except ValueError:
        raise SweepError(f"has a value that is not a number: {nums!r}", key=key) from None
    return parse_draw(key, {kind: numbers}, grid=grid, source="flag")


def load_sweep(path: str | Path | None, **overrides: Any) -> Sweep:
    """A sweep from a TOML file (``path``, or None for flags only), with ``overrides`` (the
    ``[sweep]`` keys given as flags, and ``vary`` / ``grid`` lists of :class:`Draw` added)."""
    table: dict[str, Any] = {}
    source = "<flags>"
    base = Path.cwd()
    if path is not None:
        path = Path(path)
        source, base = str(path), path.parent
        try:
            table = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise SweepError("file not found", source=source) from None
        except (OSError, UnicodeDecodeError) as e:
            raise SweepError(f"cannot be read: {e}", source=source) from None
        except tomllib.TOMLDecodeError as e:
            raise SweepError(f"not valid TOML: {e}", source=source) from None
    unknown = set(table) - {"sweep", "vary", "grid"}
    if unknown:
        raise SweepError(
            f"unknown section [{sorted(unknown)[0]}]; known: sweep, vary, grid", source=source
        )
    head = dict(table.get("sweep", {}))
    for name, value in head.items():
        want = _SWEEP_KEYS.get(name)
        if want is None:
            raise SweepError(f"unknown key; known: {', '.join(_SWEEP_KEYS)}", key=f"sweep.{name}")
        ok = isinstance(value, want) or (want is float and isinstance(value, int))
        if not ok or isinstance(value, bool):
            raise SweepError(f"must be {want.__name__}", key=f"sweep.{name}", source=source)
    head.update({k: v for k, v in overrides.items() if k not in ("vary", "grid") and v is not None})
    config_path = head.pop("config", None)
    if config_path is not None and not Path(config_path).is_absolute():
        config_path = str(base / config_path)
    nominal = load_config(config_path)
    vary = [parse_draw(k, v, grid=False, source=source) for k, v in table.get("vary", {}).items()]
    grid = [parse_draw(k, v, grid=True, source=source) for k, v in table.get("grid", {}).items()]
    sweep = Sweep(
        nominal=nominal,
        rigs=int(head.get("rigs", 1)),
        seed=int(head.get("seed", 0)),
        duration_s=float(head.get("duration_s", 20.0)),
        controllers=tuple(head.get("controllers", ("hinf",))),
        scenarios=tuple(head.get("scenarios", ("unperturbed",))),
        band_m=float(head.get("band_m", 5e-4)),
        design_from=str(head.get("design_from", "nominal")),
        vary=vary + list(overrides.get("vary") or []),
        grid=grid + list(overrides.get("grid") or []),
        source=source,
    )
    sweep.check()
    return sweep


def rig_config(nominal: dict[str, dict[str, Any]], rig: tuple[tuple[str, float], ...]) -> RigConfig:
    """The simulated rig's configuration: the nominal one with the rig's values."""
    return config_from_dict(_with_values(nominal, rig, rig_only=None), "sweep rig")


def controller_config(
    nominal: dict[str, dict[str, Any]],
    rig: tuple[tuple[str, float], ...],
    design_from: str = "nominal",
) -> RigConfig:
    """What the controllers are told: the nominal configuration with the rig's values of keys
    outside the rig-only sections, and (``design_from="rig"``) of the plant keys an
    identification estimates (:data:`IDENTIFIED_KEYS`)."""
    told = _with_values(nominal, rig, rig_only=False)
    if design_from == "rig":
        identified = tuple((k, v) for k, v in rig if k in IDENTIFIED_KEYS)
        told = _with_values(told, identified, rig_only=None)
    return config_from_dict(told, "sweep controller")


def _with_values(
    nominal: dict[str, dict[str, Any]], rig: tuple[tuple[str, float], ...], rig_only: bool | None
) -> dict[str, dict[str, Any]]:
    data = {section: dict(values) for section, values in nominal.items()}
    start: dict[str, float] = {}
    for text, value in rig:
        key = ParamKey.parse(text)
        if rig_only is not None and key.rig_only != rig_only:
            continue
        if key.section == "start":
            start[key.name] = float(value)
        elif key.index is None:
            kind = SCHEMA[key.section][key.name].kind
            data[key.section][key.name] = round(value) if kind == "int" else float(value)
        else:
            items = list(data[key.section][key.name])
            items[key.index] = float(value)
            data[key.section][key.name] = items
    if start:
        x1, _, _, x4, _ = data["initial"]["x0"]
        half = 0.5 * float(data["plant"]["c"])
        gap = start.get("gap", (x1 - x4) / (0.5 * float(nominal["plant"]["c"])))
        x4 = start.get("x4", x4)
        data["initial"]["x0"] = [x4 + gap * half, 0.0, 0.0, x4, 0.0]
    return data
