"""Sweep throughput: the same sweep on joblib's local processes and on a Dask LocalCluster.

    python bench/bench_sweep.py [--runs 1000] [--duration 20] [--workers N] [--json]

The sweep is the committed population (``ecp_rt/data/sweeps/population.toml``) cut to ``--runs``
runs of the H-infinity controller, unperturbed scenario, ``--duration`` s each (the population's
spread of rigs and starts, so stick-slip and contact events happen as in the real sweep). It runs
once through each engine with ``--workers`` processes (default: one per CPU): local joblib, then a
``distributed.LocalCluster`` behind a real scheduler (one thread per worker process). Printed: wall
time, runs/s, simulated seconds per wall second, and whether both gave the same rows.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from ecp_rt.sweep.engine import execute
from ecp_rt.sweep.spec import load_sweep

POPULATION = os.path.join(
    os.path.dirname(__file__), "..", "ecp_rt", "data", "sweeps", "population.toml"
)


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--runs", type=int, default=1000)
    p.add_argument("--duration", type=float, default=20.0, help="simulated seconds per run")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    sweep = load_sweep(
        POPULATION,
        rigs=a.runs,
        duration_s=a.duration,
        controllers=("hinf",),
        scenarios=("unperturbed",),
    )
    runs = sweep.runs()
    out: dict = {"runs": len(runs), "duration_s": a.duration, "workers": a.workers}

    def figures(result) -> dict:
        return {
            "where": result.where,
            "wall_s": round(result.wall_s, 2),
            "runs_per_s": round(len(result.rows) / result.wall_s, 2),
            "x_real_time": round(len(result.rows) * a.duration / result.wall_s, 1),
            "failed": result.failed,
        }

    local = execute(runs, jobs=a.workers)
    out["local"] = figures(local)

    from distributed import LocalCluster

    t0 = time.perf_counter()
    with LocalCluster(
        n_workers=a.workers, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        out["cluster_start_s"] = round(time.perf_counter() - t0, 2)
        dask = execute(runs, scheduler=cluster.scheduler_address)
    out["dask"] = figures(dask)
    out["same_rows"] = _strip(local.rows) == _strip(dask.rows)
    out["dask_over_local_wall"] = round(dask.wall_s / local.wall_s, 2)
    if a.json:
        print(json.dumps(out, indent=2))
        return
    print(f"sweep benchmark: {out['runs']} runs x {a.duration:g} s, {a.workers} workers")
    for name in ("local", "dask"):
        f = out[name]
        print(
            f"  {name:5s} ({f['where']}): {f['wall_s']:.1f} s wall, {f['runs_per_s']:.1f} runs/s, "
            f"{f['x_real_time']:.0f}x real time in all, {f['failed']} failed"
        )
    print(f"  LocalCluster start-up {out['cluster_start_s']:.1f} s (not in its wall time)")
    print(
        f"  dask / local wall time: {out['dask_over_local_wall']:.2f}; "
        f"same rows: {'yes' if out['same_rows'] else 'NO'}"
    )


def _strip(rows: list[dict]) -> list[dict]:
    """The rows without what depends on where they ran (wall time per run)."""
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


if __name__ == "__main__":
    main()
