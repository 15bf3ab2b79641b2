"""``ecp-rt sweep``: closed-loop runs over a population of rigs (see :mod:`ecp_rt.sweep`)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from ecp_rt.cli.args import check_output_file, positive_float
from ecp_rt.cli.args import print_json as _print_json

EPILOG = """\
sweep file (TOML; flags override its [sweep] keys and add to [vary] and [grid]):
  [sweep]  rigs, seed, duration_s, controllers, scenarios, band_m, config,
           design_from
  [vary]   "plant.fc1" = {scale = [0.5, 1.5]}      a factor of the nominal value, uniform
           "plant.c" = {log_scale = [0.5, 2]}      a factor, log-uniform
           "simulation.noise_std_m" = {uniform = [0, 2e-6]}   an absolute value, uniform
           "initial.x0[3]" = {uniform = [-0.03, 0.03]}        one element of a list key
  [grid]   "plant.k" = {scale = [0.7, 1, 1.3]}     every combination, with every Monte Carlo rig
           "plant.ab" = {values = [0.004, 0.005]}
Keys of [plant], [simulation], [initial] and [encoder] change the simulated rig only; the
controllers keep the nominal model, unless design_from = "rig" (--design-from rig) tells them the
rig's values of the [plant] keys an identification fit estimates (a perfect commissioning).
Every draw derives from the seed: the same sweep gives the same rows on this machine and on a
cluster.

metrics per run (of x4 = qo - qdo on the true simulated state; Parquet columns carry units):
  settling_time       last entry into |x4| <= band_m, judged over the whole run (null: never)
  band_margin         band_m - max |x4| over the last 5 s (negative: ends outside the band)
  overshoot           largest excursion past the set point, opposite the initial error
  peak_force, iae, rms_after_settling, final_error
  residual_p2p        peak-to-peak of x4 over the last 5 s
  stalled             ends outside the band with cart 2 at rest
A run succeeds if it settles within 5 s and moves less than 0.2 mm peak-to-peak at the end.

where the runs go: local worker processes (all cores; --jobs N), or a Dask cluster with --dask
tcp://HOST:8786 or $DASK_SCHEDULER_ADDRESS (its workers need ecp-rt installed). Ctrl-C keeps the
finished rows (written, marked incomplete).

exit codes: 0 done (failed runs are rows), 2 bad sweep file or flag, 4 output not writable,
5 Dask scheduler unreachable, 130 interrupted (the finished rows written)."""


def cmd_sweep(args: argparse.Namespace) -> int:
    """``ecp-rt sweep``."""
    from ecp_rt.progress import Progress
    from ecp_rt.sweep.engine import execute
    from ecp_rt.sweep.spec import load_sweep, parse_flag
    from ecp_rt.sweep.table import summary, write_parquet

    if args.output:  # before the runs, not after them
        check_output_file(args.output, "the table of runs", args.overwrite)
    sweep = load_sweep(
        args.file,
        rigs=args.rigs,
        seed=args.seed,
        duration_s=args.duration,
        controllers=args.controller or None,
        scenarios=args.scenario or None,
        design_from=args.design_from,
        vary=[parse_flag(v, grid=False) for v in args.vary],
        grid=[parse_flag(g, grid=True) for g in args.grid],
    )
    runs = sweep.runs()
    progress = Progress(len(runs))
    try:
        result = execute(
            runs,
            jobs=args.jobs,
            scheduler=args.dask,
            on_row=lambda row: progress.advance(row["error"] is not None),
        )
    finally:
        progress.end()
    written = write_parquet(sweep, result, args.output) if args.output else None
    figures = []
    if args.plot:
        from ecp_rt.sweep.figures import plot_sweep

        figures = plot_sweep(sweep, result, args.plot)
    s = summary(sweep, result)
    s["sweep"]["table"] = str(written) if written else None
    s["sweep"]["figures"] = [str(f) for f in figures]
    if args.json:
        _print_json(s)
    else:
        print(_human(s))
    if result.interrupted:
        print(
            f"ecp-rt: interrupted: {len(result.rows)} of {result.planned} runs finished"
            + (f", written to {written}" if written else ""),
            file=sys.stderr,
        )
        return 130
    return 0


def _ms(v: float | None, scale: float = 1.0, fmt: str = ".2f") -> str:
    return "never" if v is None else format(v * scale, fmt)


def _human(s: dict[str, Any]) -> str:
    sw = s["sweep"]
    lines = [
        f"{sw['finished_runs']} of {sw['planned_runs']} runs ({sw['rigs']} rigs x "
        f"{len(sw['controllers'])} controllers x {len(sw['scenarios'])} scenarios, "
        f"{sw['duration_s']:g} s each) in {sw['wall_s']:.1f} s, {sw['where']}; "
        f"{sw['failed_runs']} failed",
        "",
        "controller      success  settling p50 / p95 / max (s)  overshoot p95 (mm)  "
        "peak force p95 (N)  stalled  moving",
    ]
    for name, c in s["controllers"].items():
        a = c["all"]
        m = a["metrics"]
        rate = "-" if a["success_rate"] is None else f"{100 * a['success_rate']:.1f} %"
        st = m["settling_time_s"]
        lines.append(
            f"{name:<15} {rate:>7}  {_ms(st['p50']):>8} / {_ms(st['p95']):>6} / "
            f"{_ms(st['max']):>6}        {_ms(m['overshoot_m']['p95'], 1e3, '.1f'):>10}  "
            f"{_ms(m['peak_force_n']['p95']):>18}  {a['stalled']:>7}  {a['moving_at_end']:>6}"
        )
    if sw["errors"]:
        lines += ["", "errors (first of each kind):", *(f"  {e}" for e in sw["errors"])]
    if sw["table"]:
        lines += ["", f"table: {sw['table']}"]
    if sw["figures"]:
        lines += ["figures:", *(f"  {f}" for f in sw["figures"])]
    return "\n".join(lines)


def add_command(subparsers: argparse._SubParsersAction) -> None:
    """Add ``ecp-rt sweep``."""
    from ecp_rt.control.registry import CONTROLLERS
    from ecp_rt.plant.scenarios import SCENARIOS

    p = subparsers.add_parser(
        "sweep",
        help="closed-loop runs over a population of rigs (Monte Carlo and grids), in parallel",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run every controller on every rig of a sweep (a TOML file and/or flags) "
        "and summarize: success rate, settling time, overshoot, force, stick-slip.",
        epilog=EPILOG,
    )
    p.add_argument("file", nargs="?", metavar="SWEEP.toml", help="the sweep file (optional)")
    p.add_argument("--rigs", type=int, metavar="N", help="Monte Carlo rigs (sweep.rigs)")
    p.add_argument("--seed", type=int, metavar="S", help="seed of every draw (sweep.seed)")
    p.add_argument(
        "--duration", type=positive_float, metavar="S", help="s per run (sweep.duration_s)"
    )
    p.add_argument(
        "--controller",
        action="append",
        choices=CONTROLLERS,
        default=[],
        help="a controller to run (repeatable; sweep.controllers)",
    )
    p.add_argument(
        "--scenario",
        action="append",
        choices=sorted(SCENARIOS),
        default=[],
        help="a scenario (repeatable; sweep.scenarios)",
    )
    p.add_argument(
        "--design-from",
        choices=("nominal", "rig"),
        help="what the controllers are told: the nominal model (default) or each rig's "
        "identifiable values, a perfect commissioning (sweep.design_from)",
    )
    p.add_argument(
        "--vary",
        action="append",
        default=[],
        metavar="KEY=KIND:LOW:HIGH",
        help="Monte Carlo key, e.g. plant.fc1=scale:0.5:1.5 (repeatable)",
    )
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="KEY=KIND:V1,V2",
        help="grid key, e.g. plant.k=scale:0.7,1,1.3 (repeatable)",
    )
    p.add_argument("-o", "--output", metavar="F.parquet", help="write the table of runs here")
    p.add_argument("--overwrite", action="store_true", help="replace the -o file if it exists")
    p.add_argument("--plot", metavar="DIR", help="write the figures into DIR")
    p.add_argument(
        "--jobs", type=int, default=-1, metavar="N", help="local processes (default: all CPUs)"
    )
    p.add_argument(
        "--dask", metavar="ADDRESS", help="Dask scheduler, e.g. tcp://host:8786 (or $DASK_...)"
    )
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_sweep)
