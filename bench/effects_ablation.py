"""Which of the physics the plain model leaves out costs the controller: the rigs of
``ecp_rt/data/sweeps/effects.toml`` (the same draws of every key), each run once with all its
effects and once with each group of them taken out (the rig's keys of that group dropped, so the
plant has it off), the controllers told each rig's values (the sweep's ``design_from``).

    python bench/effects_ablation.py [--rigs 100] [--scenario perturbed|unperturbed|both]
        [--friction-scale 0.8] [--jobs 2]

Prints the success rate (docs/sweeps.md: settled within 5 s, moving less than 0.2 mm at the end)
per group; ``all effects out`` is the same rigs without any of them.
"""

from __future__ import annotations

import argparse
import dataclasses
from concurrent.futures import ProcessPoolExecutor
from importlib import resources

from ecp_rt.sweep.runner import run_one
from ecp_rt.sweep.spec import RunSpec, load_sweep
from ecp_rt.sweep.table import succeeded

GROUPS = {
    "none out": (),
    "static friction out": ("plant.fs_ratio", "plant.stribeck_v"),
    "asymmetry out": ("plant.fc_asym",),
    "lag out": ("plant.amp_lag_s",),
    "ripple out": ("plant.ripple",),
    "force scale out": ("plant.force_scale",),
}
GROUPS["all effects out"] = tuple(p for group in GROUPS.values() for p in group)


def without(spec: RunSpec, prefixes: tuple[str, ...], friction_scale: float) -> RunSpec:
    """``spec`` with the rig's keys that start with any of ``prefixes`` dropped, its controller's
    filter at ``friction_scale`` of the Coulomb levels."""
    rig = tuple(kv for kv in spec.rig if not kv[0].startswith(prefixes))
    return dataclasses.replace(
        spec, rig=(*rig, ("controller.filter_friction_scale", friction_scale))
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rigs", type=int, default=100)
    ap.add_argument("--scenario", default="perturbed", choices=("perturbed", "unperturbed", "both"))
    ap.add_argument("--friction-scale", type=float, default=0.8, help="filter_friction_scale")
    ap.add_argument("--controller", default="hinf")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    path = resources.files("ecp_rt.data").joinpath("sweeps/effects.toml")
    scenarios = ("unperturbed", "perturbed") if args.scenario == "both" else (args.scenario,)
    sweep = load_sweep(
        str(path), rigs=args.rigs, controllers=(args.controller,), scenarios=scenarios
    )
    print(
        f"{args.rigs} rigs of {path.name}, {args.controller} (filter friction "
        f"x{args.friction_scale:g}), {args.scenario}, told the rig"
    )
    with ProcessPoolExecutor(args.jobs) as pool:
        for name, prefixes in GROUPS.items():
            specs = [without(s, prefixes, args.friction_scale) for s in sweep.runs()]
            rows = list(pool.map(run_one, specs))
            ok = sum(map(succeeded, rows))
            print(
                f"  {name:20s} success {ok} of {len(rows)} ({100 * ok / len(rows):.0f} %)",
                flush=True,
            )


if __name__ == "__main__":
    main()
