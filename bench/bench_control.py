"""Controller and simulation speed: prints medians (the machine may be shared: rerun on an idle
one).

    python bench/bench_control.py [--repeat 7] [--json]

Targets: one controller step <= 20 us median in CPython; a 10 s closed-loop simulation
at 1 kHz in <= 1 s wall (>= 10x faster than real time).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from ecp_rt.config import load_config
from ecp_rt.design import design_from_config
from ecp_rt.plant import SimulatedPlant
from ecp_rt.scenarios import SCENARIOS, make_controller, run_closed_loop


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
    for name in ("hinf", "hinf-nominal", "pi"):
        out["controller_step_us"][name] = step_us(make_controller(name, cfg, des), y_seq, a.repeat)
    plant = SimulatedPlant(cfg, disturbance=SCENARIOS["perturbed"].disturbance)
    forces = list(trace.tau)
    t0 = time.perf_counter()
    for f in forces:
        plant.step(f)
    out["plant_step_us"] = (time.perf_counter() - t0) / len(forces) * 1e6
    for scenario in ("unperturbed", "perturbed"):
        walls = []
        for _ in range(a.repeat):
            ctrl = make_controller("hinf", cfg, des)
            t0 = time.perf_counter()
            run_closed_loop(cfg, ctrl, SCENARIOS[scenario], 10.0)
            walls.append(time.perf_counter() - t0)
        out["sim_10s_wall_s"][scenario] = statistics.median(walls)
    if a.json:
        print(json.dumps(out, indent=2))
        return
    for name, us in out["controller_step_us"].items():
        print(f"controller step {name:13s} median {us:6.2f} us   (target <= 20 us)")
    print(
        f"plant step (10 sub-steps)     {out['plant_step_us']:6.2f} us   (one pass over the "
        "perturbed run)"
    )
    for scenario, wall in out["sim_10s_wall_s"].items():
        print(
            f"10 s closed loop at 1 kHz, {scenario:11s} median {wall:5.3f} s wall = "
            f"{10.0 / wall:5.1f}x real time (target >= 10x)"
        )


if __name__ == "__main__":
    main()
