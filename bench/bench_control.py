"""Controller and simulation speed: prints medians (the machine may be shared: rerun on an idle
one).

    python bench/bench_control.py [--repeat 7] [--json]

Figures: one controller step; one plant step over the perturbed run (exact steps where no event
happens, located sub-steps where one does, and the sub-steps alone for comparison); the closed loop
plant + H-infinity controller as a sweep runs it (``ecp_rt.studies.scenarios.simulate``, 10 s at 1
kHz) in times real time, on one core.

Targets: one controller step <= 20 us median in CPython; the closed loop >= 100x real time per
core, both scenarios.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from ecp_rt.config import load_config
from ecp_rt.control.registry import make_controller
from ecp_rt.design.hinf import design_from_config
from ecp_rt.plant.scenarios import SCENARIOS
from ecp_rt.plant.simulated import SimulatedPlant
from ecp_rt.studies.scenarios import run_closed_loop, simulate


def step_us(controller, y_seq, repeat: int) -> float:
    """Median over ``repeat`` runs of the mean time per step over ``y_seq`` (a recorded closed
    loop)."""
    runs = []
    for _ in range(repeat):
        controller.reset()
        t0 = time.perf_counter()
        for y1, y2 in y_seq:
            controller.step(y1, y2)
        runs.append((time.perf_counter() - t0) / len(y_seq) * 1e6)
    return statistics.median(runs)


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--repeat", type=int, default=7)
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    cfg = load_config()
    des = design_from_config(cfg)
    # realistic measurement sequence: the hinf closed loop of the perturbed experiment
    trace = run_closed_loop(cfg, make_controller("hinf", cfg, des), SCENARIOS["perturbed"], 10.0)
    y_seq = [tuple(row) for row in trace.y]
    out: dict = {"controller_step_us": {}, "sim_10s_wall_s": {}, "plant_step_us": None}
    for name in ("hinf", "hinf-nominal", "pid", "pi-paper"):
        out["controller_step_us"][name] = step_us(make_controller(name, cfg, des), y_seq, a.repeat)
    forces = list(trace.tau)
    for label, exact in (("plant_step_us", True), ("plant_substeps_only_step_us", False)):
        runs = []
        for _ in range(a.repeat):
            plant = SimulatedPlant(cfg, disturbance=SCENARIOS["perturbed"].disturbance)
            if not exact:
                plant._exact = None  # every period through the located sub-steps
            t0 = time.perf_counter()
            for f in forces:
                plant.step(f)
            runs.append((time.perf_counter() - t0) / len(forces) * 1e6)
        out[label] = statistics.median(runs)
    for scenario in ("unperturbed", "perturbed"):
        walls = []
        for _ in range(a.repeat):
            ctrl = make_controller("hinf", cfg, des)
            t0 = time.perf_counter()
            simulate(cfg, ctrl, scenario, 10.0)
            walls.append(time.perf_counter() - t0)
        out["sim_10s_wall_s"][scenario] = statistics.median(walls)
    if a.json:
        print(json.dumps(out, indent=2))
        return
    for name, us in out["controller_step_us"].items():
        print(f"controller step {name:13s} median {us:6.2f} us   (target <= 20 us)")
    print(
        f"plant step, perturbed run      {out['plant_step_us']:6.2f} us   (exact steps; "
        f"{out['plant_substeps_only_step_us']:.2f} us with the located sub-steps alone)"
    )
    for scenario, wall in out["sim_10s_wall_s"].items():
        print(
            f"10 s closed loop at 1 kHz, {scenario:11s} median {wall:5.3f} s wall = "
            f"{10.0 / wall:5.1f}x real time per core (target >= 100x)"
        )


if __name__ == "__main__":
    main()
