"""``ecp-rt identify plan | run``: the identification experiments (see :mod:`ecp_rt.ident`)."""

from __future__ import annotations

import argparse
import sys

from ecp_rt.cli.args import EPILOG_UNITS
from ecp_rt.cli.args import print_json as _print_json

PLAN_EPILOG = """\
Run them in the order printed on a zeroed rig (ecp-rt zero) with the carts near the middle of the
travel; each starts and ends at rest, and refuses to start when its reach would leave the travel.
`chirp` runs a second time with the rig's brass weights on cart 1 (2 kg recommended: the ECP-210's
four 500 g weights) and --added-mass-kg: the same force then moves a known extra mass, which
separates cart 1's mass from the amplifier's force scale. --json gives the steps as data (the
experiment, the added mass, the room cart 1 needs, what to do before each, the arguments)."""

RUN_EPILOG = """\
The experiment drives cart 1 (cart 2 only through the backlash), relative to where the carts are
when it starts. Every limit of `ecp-rt run` holds (force, travel, jumps, faults, watchdog); on top,
the experiment keeps 10 mm from each travel limit, never asks for more than its own force ceiling,
and ends within its longest duration (ecp-rt identify plan). The log has the format of
`ecp-rt run` plus an `experiment` metadata record: the definition and the added mass.

exit codes: as `ecp-rt run` (0 finished; 6 a safety stop, also an experiment that would leave the
travel and so never moved; 2 bad arguments; 4 log; 5 board)."""


def cmd_plan(args: argparse.Namespace) -> int:
    """``ecp-rt identify plan``: the experiments, their duration, force and what they identify,
    and the runs in order with what to do before each."""
    from ecp_rt.ident.experiments import (
        EXPERIMENTS,
        RECOMMENDED_ADDED_MASS_KG,
        ZERO_POSE,
        plan_steps,
    )

    steps = plan_steps()
    if args.json:
        _print_json(
            {
                "experiments": [e.describe() for e in EXPERIMENTS.values()],
                "zero_pose": ZERO_POSE,
                "recommended_added_mass_kg": RECOMMENDED_ADDED_MASS_KG,
                "steps": [step.describe(i) for i, step in enumerate(steps, 1)],
                "then": "ecp-rt identify fit <the logs> -o rig.toml",
            }
        )
        return 0
    print(f"{'experiment':10s} {'at most':>8s} {'force':>7s}  {'identifies':26s} what it does")
    for e in EXPERIMENTS.values():
        print(
            f"{e.name:10s} {e.max_duration_s:6.1f} s {e.force_range_n:5.1f} N  "
            f"{', '.join(e.identifies):26s} {e.summary}"
        )
    print(f"\nzero the encoders {ZERO_POSE}.\nthen, in this order:")
    for i, step in enumerate(steps, 1):
        below, above = step.room_m()
        mass = f" --added-mass-kg {step.added_mass_kg:g}" if step.added_mass_kg else ""
        print(
            f"{i}. ecp-rt identify run {step.experiment}{mass}  (cart 1 needs "
            f"{below * 1e3:.0f} mm below and {above * 1e3:.0f} mm above it; {step.before})"
        )
    total = sum(EXPERIMENTS[step.experiment].max_duration_s for step in steps)
    print(
        f"at most {total:.0f} s of rig time (the moves that end on motion are usually shorter); "
        "then ecp-rt identify fit <the logs> -o rig.toml"
    )
    return 0


FIT_EPILOG = """\
The fit simulates every logged experiment with the project's plant from the logged amplifier
command (its rate, delay and the encoder's quantization as logged), in pieces of 0.25 s that start
at rest or from the smoothed measured state, and adjusts m1, m2, sigma01, sigma02, fc1, fc2, k,
c, ab and the force scale with scipy.optimize.least_squares (soft-L1 loss, bounds) from
closed-form starts. Intervals: 95 %, cluster jackknife over the pieces. The logs must
determine every parameter: the five experiments of `ecp-rt identify plan` and the chirp once more
with --added-mass-kg (else the mass and the force scale cannot be told apart).

Extensions (--extensions): lag (amp_lag_s, the amplifier's first-order lag), static (fs_ratio1,
fs_ratio2: a static friction level above the Coulomb level, with the configured Stribeck
velocities), asymmetry (fc_asym1, fc_asym2: Coulomb levels that differ by direction), stribeck
(stribeck_v1: cart 1's Stribeck velocity; needs static). With auto they are tried only when the
plain model leaves residuals beyond 3x the encoder's noise floor, each started where it leaves the
model as it was; one
is kept when it lowers the leave-one-piece-out prediction loss by 5 % or more (held-out logs
count too), then the next is tried on top. When the model chosen still misses, each interval
also carries a model term: how far the estimate moved between it and the nearest other model.

The output is a TOML overlay of [plant] for --config, with the logs' SHA-256, the residuals and
the intervals as comments. ab is relative to the encoder zero the logs were taken with: do not
re-zero between identification and control.

exit codes: 0 fitted; 2 a log unfit for identification (not an experiment, unfinished, cut
short, saturated, carts that never moved, logs of different rigs) or parameters the logs do not
determine, or a zero pose the fit cannot represent (contact edges beyond the travel); 4 a log
cannot be read or the output not written; 7 the estimates are not usable (the solver did not
converge, an estimate lies on a bound of the fit or outside its plausible range: each reason on
stderr and in --json's "problems"; no overlay is written)."""


def cmd_fit(args: argparse.Namespace) -> int:
    """``ecp-rt identify fit``: the plant's parameters from experiment logs."""
    from pathlib import Path

    from ecp_rt.cli.args import check_output_file
    from ecp_rt.cli.exit_codes import EXIT_FIT_UNUSABLE
    from ecp_rt.errors import OutputError, UsageError
    from ecp_rt.ident.fit import fit_logs, unit_label
    from ecp_rt.ident.logs import check_together, load_experiment_log
    from ecp_rt.ident.report import model_description, overlay_toml, plot_fit, sweep_toml
    from ecp_rt.ident.starts import starting_values
    from ecp_rt.progress import Heartbeat

    out = Path(args.output) if args.output else None
    sweep = Path(args.sweep) if args.sweep else None
    if sweep is not None and out is None:
        raise UsageError("--sweep needs -o: the sweep's controllers use the written overlay")
    for path, what in ((out, "the overlay"), (sweep, "the sweep file")):
        if path is not None:
            check_output_file(path, what, args.overwrite)  # before minutes of fitting
    logs = [load_experiment_log(p) for p in args.logs]
    held = [load_experiment_log(p) for p in args.hold_out]
    check_together(logs + held)
    heartbeat = Heartbeat("identify fit")
    heartbeat.beat(f"{len(logs)} logs, from the closed-form starts", force=True)
    result = fit_logs(
        logs,
        starting_values(logs),
        held,
        max_evaluations=args.max_evaluations,
        progress=heartbeat.beat,
        extensions=args.extensions,
    )
    plots = [str(p) for p in plot_fit(result, logs + held, args.plot)] if args.plot else []
    if result.problems:
        if args.json:
            _print_json({**result.as_dict(), "output": None, "sweep": None, "plots": plots})
        for problem in result.problems:
            print(f"ecp-rt: identify fit: {problem}", file=sys.stderr)
        print(
            "ecp-rt: identify fit: the estimates are not usable; no overlay written",
            file=sys.stderr,
        )
        return EXIT_FIT_UNUSABLE
    diagnosis = result.diagnosis
    if diagnosis is not None and diagnosis.mismatched:  # usable, but the lab must know
        print(f"ecp-rt: identify fit: warning: {diagnosis.verdict}", file=sys.stderr)
        for advice in diagnosis.advice:
            print(f"ecp-rt: identify fit:   {advice}", file=sys.stderr)
    for warning in result.interval_warnings:
        print(f"ecp-rt: identify fit: warning: {warning}", file=sys.stderr)
    text = overlay_toml(result, logs, held)
    writes = [(out, text)] if out is not None else []
    if sweep is not None and out is not None:
        writes.append((sweep, sweep_toml(result, out, sweep)))
    for path, content in writes:
        try:
            path.write_text(content, encoding="utf-8")
        except OSError as e:
            raise OutputError(f"cannot write {path}: {e.strerror or e}") from None
    if args.json:
        _print_json(
            {
                **result.as_dict(),
                "output": str(out) if out else None,
                "sweep": str(sweep) if sweep else None,
                "plots": plots,
            }
        )
        return 0
    if out is None:
        print(text, end="")
        return 0
    for p in result.params:
        v, ci = result.values[p], result.ci95[p]
        print(f"{p:12s} {v:12.6g} +- {ci:<10.3g} {unit_label(p)}")
    for held_path, rms in result.held_out_rms_counts.items():
        print(f"held out     {held_path}: {rms:.2f} counts RMS")
    print(f"model        {model_description(result)}")
    if diagnosis is not None:
        print(f"explained    {diagnosis.verdict}")
    print(f"wrote {out} ({result.segments} pieces, {result.wall_s:.0f} s)")
    if sweep is not None:
        print(f"wrote {sweep}: `ecp-rt sweep {sweep}` checks the controller over the intervals")
    return 0


def add_command(subparsers: argparse._SubParsersAction) -> None:
    """Add ``ecp-rt identify`` with its ``plan`` and ``run`` subcommands."""
    from ecp_rt.cli.args import board_options, log_and_mode_options, sim_plant_option
    from ecp_rt.cli.run import cmd_run
    from ecp_rt.ident.experiments import EXPERIMENTS

    fmt = argparse.RawDescriptionHelpFormatter
    p = subparsers.add_parser(
        "identify",
        help="identify a rig: experiments the daemon runs, then a fit of the plant to their logs",
        description="Commissioning a rig: `plan` lists the experiments, `run` runs one and logs "
        "it (MCAP).",
    )
    sub = p.add_subparsers(dest="identify_command", metavar="COMMAND", required=True)

    q = sub.add_parser(
        "plan",
        help="list the experiments: duration, force, what each identifies",
        epilog=PLAN_EPILOG,
        formatter_class=fmt,
    )
    q.add_argument("--json", action="store_true", help="the definitions as JSON")
    q.set_defaults(func=cmd_plan)

    q = sub.add_parser(
        "run",
        help="run one experiment against a board and log it",
        epilog=RUN_EPILOG + "\n\n" + EPILOG_UNITS,
        formatter_class=fmt,
    )
    q.add_argument("experiment", choices=list(EXPERIMENTS), help="the experiment (see plan)")
    board_options(q)
    q.add_argument(
        "--added-mass-kg",
        type=float,
        default=0.0,
        metavar="KG",
        help="mass added to cart 1 for this run (the brass weights; sim: simulated) (default 0)",
    )
    log_and_mode_options(q, "identify-<experiment>-<backend>", "")
    sim_plant_option(q)
    q.add_argument(
        "--json", action="store_true", help="print the run summary as one JSON object on stdout"
    )
    q.set_defaults(func=cmd_run, duration=None, rate=None, controller="hinf", scenario=None)

    q = sub.add_parser(
        "fit",
        help="fit the plant's parameters to experiment logs; write a --config overlay",
        epilog=FIT_EPILOG,
        formatter_class=fmt,
    )
    q.add_argument("logs", nargs="+", metavar="LOG", help="identification logs (MCAP)")
    q.add_argument(
        "-o", "--output", metavar="F.toml", help="write the overlay here (default: stdout)"
    )
    q.add_argument("--overwrite", action="store_true", help="replace the -o file if it exists")
    q.add_argument(
        "--hold-out",
        action="append",
        default=[],
        metavar="LOG",
        help="a log predicted with the fitted parameters but not fitted (cross-validation); "
        "repeatable",
    )
    q.add_argument("--plot", metavar="DIR", help="measured vs simulated, one PNG per log, into DIR")
    q.add_argument(
        "--sweep",
        metavar="F.toml",
        help="also write a sweep file over the 95 %% intervals (with -o): `ecp-rt sweep F.toml` "
        "then runs the controller designed from the overlay on rigs within them",
    )
    q.add_argument(
        "--max-evaluations",
        type=int,
        default=60,
        metavar="N",
        help="solver iterations at most (default 60)",
    )
    q.add_argument(
        "--extensions",
        type=extensions_arg,
        default="auto",
        metavar="auto|none|NAME[,NAME]",
        help="physics beyond the plain model (see below): auto (default) tries them when the "
        "plain model does not explain the logs and keeps what predicts the pieces better; none "
        "fits the plain model; names fit exactly that model",
    )
    q.add_argument("--json", action="store_true", help="the estimates and intervals as JSON")
    q.set_defaults(func=cmd_fit)


def extensions_arg(text: str) -> str | tuple[str, ...]:
    """``--extensions``: auto, none, or a comma-separated list of EXTENSIONS names."""
    from ecp_rt.ident.fit import EXTENSIONS, missing_requirement

    if text in ("auto", "none"):
        return text
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in EXTENSIONS]
    if not names or unknown:
        raise argparse.ArgumentTypeError(
            f"{text!r}: give auto, none, or names from {', '.join(EXTENSIONS)} (comma-separated)"
        )
    if (why := missing_requirement(names)) is not None:
        raise argparse.ArgumentTypeError(f"{text!r}: {why}")
    return names
