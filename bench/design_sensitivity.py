"""How the closed loop of one identified rig moves with 1 % errors in what its controller is told:
the design from the true plain parameters, from the fit, and from the truth with each parameter
off by -1 % and +1 %, both scenarios, with where cart 2 first comes to rest after the soft start.

    python bench/bench_identify.py --rigs 2 --seed 3 --added-mass-kg 2 --effects --json > runs.jsonl
    python bench/design_sensitivity.py runs.jsonl [--line 1]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from bench_identify import PARAMS, closed_loop

from ecp_rt.config import load_config
from ecp_rt.control.registry import make_controller
from ecp_rt.design.hinf import design_from_config
from ecp_rt.studies.scenarios import simulate


def first_rest_m(rig: dict[str, float], believed: dict[str, float]) -> float:
    """|x4| where cart 2 first stays put for 0.5 s after 1.5 s, perturbed scenario (m)."""
    base = load_config()
    cfg = base.with_overrides({"plant": believed}, "believed rig")
    controller = make_controller("hinf", cfg, design_from_config(cfg))
    true_cfg = base.with_overrides({"plant": rig}, "true rig")
    t, x4, _ = simulate(true_cfg, controller, "perturbed", 8.0, cfg.plant.force_scale)
    window = round(0.5 / (t[1] - t[0]))
    for i in np.nonzero(t >= 1.5)[0]:
        if np.ptp(x4[i : i + window]) < 1e-6:
            return float(abs(x4[i]))
    return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", help="bench_identify.py --json output")
    ap.add_argument("--line", type=int, default=1, help="which rig (its line, from 1)")
    args = ap.parse_args()
    with open(args.runs, encoding="utf-8") as f:
        run = json.loads(f.readlines()[args.line - 1])
    rig = run["rig"]
    truth = {p: rig[p] for p in PARAMS}
    cases = [("truth", truth), ("fit", run["fit"]["values"])]
    cases += [
        (f"truth, {p} x{k:g}", {**truth, p: truth[p] * k}) for p in PARAMS for k in (0.99, 1.01)
    ]
    for label, believed in cases:
        settle = [m.settling_time_s for m in closed_loop(rig, believed)]
        shown = ", ".join("never" if s is None else f"{s:.3f} s" for s in settle)
        rest = first_rest_m(rig, believed) * 1e3
        print(f"{label:28s} settling {shown}; cart 2 first at rest {rest:.3f} mm off", flush=True)


if __name__ == "__main__":
    main()
