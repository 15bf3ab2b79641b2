"""Robustness scan of the design knobs: closed-loop runs over a grid and a set of plant/IC
perturbations.

The defaults in ecp_rt/data/default_rig.toml were chosen with this script (see docs/design.md,
"Tuning"): it prints, per grid point and controller, how many perturbed cases meet the
targets (settling within 0.5 mm by 3.1 s and final error <= 0.1 mm at 10 s) and the spread of the
metrics. Usage:

    python bench/scan_design.py                      # the documented grid
    python bench/scan_design.py --rho 100 --noise 2e-3 --lambda1 300 --gamma-factor 2.5
"""

from __future__ import annotations

import argparse
import itertools
import json
import multiprocessing as mp

from ecp_rt.config import load_config
from ecp_rt.control.registry import make_controller
from ecp_rt.design.hinf import design_from_config
from ecp_rt.plant.scenarios import SCENARIOS
from ecp_rt.studies.scenarios import metrics, run_closed_loop

PERTURBATIONS: dict[str, dict] = {
    "nominal": {},
    "friction+33%": {"plant": {"fc1": 0.40, "fc2": 0.27}},
    "friction-33%": {"plant": {"fc1": 0.20, "fc2": 0.13}},
    "m1+12%,k-18%": {"plant": {"m1": 1.45, "k": 330.0}},
    "x0 small": {"initial": {"x0": [-0.01, 0.0, 0.0, 0.01, 0.0]}},
    "x0 beyond": {"initial": {"x0": [0.02, 0.0, 0.0, 0.025, 0.0]}},
}


def evaluate(args: tuple) -> dict:
    (rho, noise, lambda1, factor), controller, duration, integral = args
    base = load_config().with_overrides(
        {
            "design": {"rho": rho, "noise_level_m": noise, "gamma_factor": factor},
            "controller": {"lambda1": lambda1, "integral": integral},
        }
    )
    design = design_from_config(base)  # designed for the nominal plant, run on the perturbed ones
    cases = {}
    for name, override in PERTURBATIONS.items():
        cfg = base.with_overrides(override, name) if override else base
        trace = run_closed_loop(
            cfg, make_controller(controller, cfg, design), SCENARIOS["unperturbed"], duration
        )
        cases[name] = metrics(trace)
    ok = sum(
        1
        for m in cases.values()
        if m["settling_time_s"] is not None
        and m["settling_time_s"] <= 3.1
        and m["final_error_m"] <= 1e-4
    )
    return {
        "rho": rho,
        "noise": noise,
        "lambda1": lambda1,
        "gamma_factor": factor,
        "controller": controller,
        "ok": ok,
        "cases": cases,
    }


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--rho", type=float, nargs="+", default=[50.0, 100.0, 200.0])
    p.add_argument("--noise", type=float, nargs="+", default=[1e-3, 2e-3])
    p.add_argument("--lambda1", type=float, nargs="+", default=[200.0, 300.0, 500.0])
    p.add_argument("--gamma-factor", type=float, nargs="+", default=[1.5, 2.5])
    p.add_argument("--controllers", nargs="+", default=["hinf", "hinf-nominal"])
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument(
        "--integral", choices=["filter", "measured"], default="filter", help="controller.integral"
    )
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    grid = list(itertools.product(a.rho, a.noise, a.lambda1, a.gamma_factor))
    work = [(g, c, a.duration, a.integral) for g in grid for c in a.controllers]
    with mp.Pool(a.jobs) as pool:
        for r in pool.imap(evaluate, work):
            if a.json:
                print(json.dumps(r), flush=True)
                continue
            settle = [m["settling_time_s"] for m in r["cases"].values()]
            final = [m["final_error_m"] * 1e3 for m in r["cases"].values()]
            peak = [m["peak_force_n"] for m in r["cases"].values()]

            def fmt(xs: list, f: str) -> str:
                return " ".join("  -  " if x is None else format(x, f) for x in xs)

            print(
                f"rho {r['rho']:5g} noise {r['noise']:.0e} l1 {r['lambda1']:4g} gf "
                f"{r['gamma_factor']:3g} {r['controller']:12s} "
                f"ok {r['ok']}/{len(settle)} | settle {fmt(settle, '5.2f')} | final mm "
                f"{fmt(final, '5.3f')} | peak N {fmt(peak, '4.1f')}",
                flush=True,
            )


if __name__ == "__main__":
    main()
