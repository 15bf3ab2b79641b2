"""A sweep's results: one Parquet row per run (units in the column names) and a summary per
controller and scenario (counts, success rate, p50/p95/max of each metric)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ecp_rt.errors import OutputError
from ecp_rt.sweep.engine import SweepResult
from ecp_rt.sweep.runner import METRIC_NAMES
from ecp_rt.sweep.spec import ParamKey, Sweep

# metric -> (column name, unit)
METRIC_COLUMNS: dict[str, str] = {
    "settling_time_s": "settling_time [s]",
    "band_margin_m": "band_margin [m]",
    "overshoot_m": "overshoot [m]",
    "peak_force_n": "peak_force [N]",
    "iae_m_s": "iae [m s]",
    "rms_after_settling_m": "rms_after_settling [m]",
    "residual_p2p_m": "residual_p2p [m]",
    "stalled": "stalled",
    "final_error_m": "final_error [m]",
}
SUCCESS_WITHIN_S = 5.0  # a run succeeds if it settles within this time ...
MOVING_P2P_M = 2e-4  # ... and cart 2 moves less than this peak-to-peak over the last 5 s
QUANTILES = (("p50", 50.0), ("p95", 95.0), ("max", 100.0))


def param_column(key: str) -> str:
    """The column of a varied key, e.g. ``"plant.fc1 [N]"``."""
    return f"{key} [{ParamKey.parse(key).unit}]"


def to_arrow(sweep: Sweep, result: SweepResult) -> Any:
    """The rows as a pyarrow Table with a fixed schema (the same columns whatever the rows hold)."""
    import pyarrow as pa

    fields = [
        ("run_id", pa.int64()),
        ("rig_id", pa.int64()),
        ("controller", pa.string()),
        ("scenario", pa.string()),
        ("noise_seed", pa.int64()),
        *[(param_column(k), pa.float64()) for k in sweep.varied_keys()],
        *[
            (METRIC_COLUMNS[m], pa.bool_() if m == "stalled" else pa.float64())
            for m in METRIC_NAMES
        ],
        ("error", pa.string()),
        ("wall [s]", pa.float64()),
    ]
    source = {name: name for name in ("run_id", "rig_id", "controller", "scenario", "noise_seed")}
    source |= {param_column(k): k for k in sweep.varied_keys()}
    source |= {METRIC_COLUMNS[m]: m for m in METRIC_NAMES}
    source |= {"error": "error", "wall [s]": "wall_s"}
    columns = {
        name: pa.array([row.get(source[name]) for row in result.rows], type=kind)
        for name, kind in fields
    }
    schema = pa.schema(fields, metadata={"ecp-rt": "sweep", "source": sweep.source})
    return pa.table(columns, schema=schema)


def write_parquet(sweep: Sweep, result: SweepResult, path: str | Path) -> Path:
    """Write the table to ``path`` (Parquet, zstd)."""
    import pyarrow.parquet as pq

    path = Path(path)
    try:
        pq.write_table(to_arrow(sweep, result), path, compression="zstd")
    except OSError as e:
        raise OutputError(f"cannot write {path}: {e}") from None
    return path


def _quantiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {name: None for name, _ in QUANTILES}
    arr = np.asarray(values, dtype=float)
    out: dict[str, float | None] = {}
    for name, q in QUANTILES:
        v = float(np.percentile(arr, q, method="inverted_cdf"))  # a run's value, no blend
        out[name] = v if math.isfinite(v) else None  # inf: more than that share never settled
    return out


def succeeded(row: dict[str, Any]) -> bool:
    """Whether a run's row is a success: it settled within SUCCESS_WITHIN_S and moves less than
    MOVING_P2P_M at the end."""
    settled = row["settling_time_s"]
    return (
        row["error"] is None
        and settled is not None
        and settled <= SUCCESS_WITHIN_S
        and row["residual_p2p_m"] <= MOVING_P2P_M
    )


def _group(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if r["error"] is None]
    settled = [r for r in ok if r["settling_time_s"] is not None]
    success = [r for r in settled if succeeded(r)]
    metrics: dict[str, Any] = {}
    for m in METRIC_NAMES:
        if m == "stalled":
            continue
        if m == "settling_time_s":  # a run that never settled counts as infinitely slow
            values = [math.inf if r[m] is None else r[m] for r in ok]
        else:
            values = [r[m] for r in ok if r[m] is not None]
        metrics[m] = _quantiles(values)
    return {
        "runs": len(rows),
        "failed": len(rows) - len(ok),
        "settled": len(settled),
        "never_settled": len(ok) - len(settled),
        "stalled": sum(1 for r in ok if r["stalled"]),
        "moving_at_end": sum(1 for r in ok if r["residual_p2p_m"] > MOVING_P2P_M),
        "success": len(success),
        "success_rate": len(success) / len(ok) if ok else None,
        "metrics": metrics,
    }


def summary(sweep: Sweep, result: SweepResult) -> dict[str, Any]:
    """The sweep's summary (``ecp-rt sweep --json``)."""
    by: dict[str, Any] = {}
    for controller in sweep.controllers:
        rows = [r for r in result.rows if r["controller"] == controller]
        by[controller] = {
            "all": _group(rows),
            "scenarios": {
                s: _group([r for r in rows if r["scenario"] == s]) for s in sweep.scenarios
            },
        }
    errors = sorted({r["error"] for r in result.rows if r["error"] is not None})
    return {
        "sweep": {
            "source": sweep.source,
            "rigs": len({r["rig_id"] for r in result.rows}),
            "seed": sweep.seed,
            "duration_s": sweep.duration_s,
            "band_m": sweep.band_m,
            "varied": sweep.varied_keys(),
            "controllers": list(sweep.controllers),
            "scenarios": list(sweep.scenarios),
            "planned_runs": result.planned,
            "finished_runs": len(result.rows),
            "failed_runs": result.failed,
            "complete": result.complete,
            "interrupted": result.interrupted,
            "where": result.where,
            "wall_s": result.wall_s,
            "success_within_s": SUCCESS_WITHIN_S,
            "moving_p2p_m": MOVING_P2P_M,
            "errors": errors[:10],
        },
        "controllers": by,
    }
