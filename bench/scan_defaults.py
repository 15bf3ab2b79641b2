"""Population check of controller variants: the committed population's first N rigs, one
controller, each variant an overlay of configuration keys on the defaults.

The controller defaults in ecp_rt/data/default_rig.toml (docs/design.md, section 8) were chosen
with this script on the first 200 rigs of ecp_rt/data/sweeps/population.toml, then confirmed on
all 1000 by `ecp-rt report`. It prints, per variant, the share of runs settled within 5 s and not
moving at 20 s (the issue's success), the runs never settled and still moving, and p50/p95
settling. Usage:

    python bench/scan_defaults.py                                   # defaults vs paper structure
    python bench/scan_defaults.py --rigs 200 \\
        --variant "fc half=controller.filter_friction_scale=0.5" \\
        --variant "centre=controller.cart1_setpoint=centre"

A variant is ``NAME=SECTION.KEY=VALUE[,SECTION.KEY=VALUE...]``; values are parsed as TOML
(numbers, true/false, "strings" or bare words).
"""

from __future__ import annotations

import argparse
import json
import tomllib
from dataclasses import replace
from importlib import resources
from typing import Any

from ecp_rt.config import PAPER_STRUCTURE
from ecp_rt.sweep.engine import execute
from ecp_rt.sweep.spec import load_sweep
from ecp_rt.sweep.table import summary


def parse_variant(text: str) -> tuple[str, dict[str, dict[str, Any]]]:
    """``NAME=SECTION.KEY=VALUE,...`` -> (name, overlay)."""
    name, sep, rest = text.partition("=")
    if not sep or not rest:
        raise SystemExit(f"--variant {text!r}: want NAME=SECTION.KEY=VALUE[,...]")
    overlay: dict[str, dict[str, Any]] = {}
    for item in rest.split(","):
        key, sep, value = item.partition("=")
        section, dot, field = key.strip().partition(".")
        if not (sep and dot):
            raise SystemExit(f"--variant {text!r}: {item!r} is not SECTION.KEY=VALUE")
        try:
            parsed = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            parsed = value.strip()  # a bare word: a string
        overlay.setdefault(section, {})[field] = parsed
    return name.strip(), overlay


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rigs", type=int, default=200, help="first N rigs of the population")
    ap.add_argument("--controller", default="hinf")
    ap.add_argument("--jobs", type=int, default=-1, help="local worker processes (-1: all CPUs)")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=KEY=VALUE,...")
    ap.add_argument("--no-baseline", action="store_true", help="skip the defaults and the paper")
    ap.add_argument("--json", action="store_true", help="one JSON line per variant")
    args = ap.parse_args()

    variants: list[tuple[str, dict[str, dict[str, Any]]]] = []
    if not args.no_baseline:
        variants += [("defaults", {}), ("paper's structure", PAPER_STRUCTURE)]
    variants += [parse_variant(v) for v in args.variant]
    population = resources.files("ecp_rt") / "data" / "sweeps" / "population.toml"
    base = load_sweep(str(population), rigs=args.rigs, controllers=[args.controller])
    print(f"# {args.rigs} rigs x {len(base.scenarios)} scenarios, controller {args.controller}")
    for name, overlay in variants:
        sweep = replace(base, nominal=base.nominal.with_overrides(overlay, name))
        result = execute(sweep.runs(), jobs=args.jobs)
        group = summary(sweep, result)["controllers"][args.controller]["all"]
        settle = group["metrics"]["settling_time_s"]
        row = {
            "variant": name,
            "overlay": overlay,
            "success_rate": group["success_rate"],
            "never_settled": group["never_settled"],
            "moving_at_end": group["moving_at_end"],
            "failed": group["failed"],
            "settling_p50_s": settle["p50"],
            "settling_p95_s": settle["p95"],
            "wall_s": round(result.wall_s, 1),
        }
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            p95 = "never" if settle["p95"] is None else f"{settle['p95']:.2f} s"
            p50 = "never" if settle["p50"] is None else f"{settle['p50']:.2f} s"
            print(
                f"{name:28s} success {100 * (group['success_rate'] or 0):5.1f} %  "
                f"never {group['never_settled']:3d}  moving {group['moving_at_end']:3d}  "
                f"failed {group['failed']}  p50 {p50}  p95 {p95}  ({result.wall_s:.0f} s)",
                flush=True,
            )


if __name__ == "__main__":
    main()
