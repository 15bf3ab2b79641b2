"""``ecp-rt identify plan | run``: the identification experiments (see :mod:`ecp_rt.ident`)."""

from __future__ import annotations

import argparse

from ecp_rt.cliargs import EPILOG_UNITS
from ecp_rt.cliargs import print_json as _print_json

PLAN_EPILOG = """\
Run them in this order on a zeroed rig (ecp-rt zero) with the carts near the middle of the travel;
each starts and ends at rest, and refuses to start when its reach would leave the travel. Run
`chirp` a second time with the rig's brass weights on cart 1 and --added-mass-kg: the same force
then moves a known extra mass, which separates cart 1's mass from the amplifier's force scale."""

RUN_EPILOG = """\
The experiment drives cart 1 (cart 2 only through the backlash), relative to where the carts are
when it starts. Every limit of `ecp-rt run` holds (force, travel, jumps, faults, watchdog); on top,
the experiment keeps 10 mm from each travel limit, never asks for more than its own force ceiling,
and ends within its longest duration (ecp-rt identify plan). The log has the format of
`ecp-rt run` plus an `experiment` metadata record: the definition and the added mass.

exit codes: as `ecp-rt run` (0 finished; 6 a safety stop, also an experiment that would leave the
travel and so never moved; 2 bad arguments; 4 log; 5 board)."""


def cmd_plan(args: argparse.Namespace) -> int:
    """``ecp-rt identify plan``: the experiments, their duration, force and what they identify."""
    from ecp_rt.ident.experiments import EXPERIMENTS

    rows = [e.describe() for e in EXPERIMENTS.values()]
    if args.json:
        _print_json({"experiments": rows})
        return 0
    total = 0.0
    print(f"{'experiment':10s} {'at most':>8s} {'force':>7s}  {'identifies':26s} what it does")
    for e in EXPERIMENTS.values():
        total += e.max_duration_s
        print(
            f"{e.name:10s} {e.max_duration_s:6.1f} s {e.force_range_n:5.1f} N  "
            f"{', '.join(e.identifies):26s} {e.summary}"
        )
    chirp = EXPERIMENTS["chirp"].max_duration_s
    print(
        f"all, and chirp again with --added-mass-kg: at most {total + chirp:.0f} s of rig time "
        "(the moves that end on motion are usually shorter)"
    )
    return 0


def add_command(subparsers: argparse._SubParsersAction) -> None:
    """Add ``ecp-rt identify`` with its ``plan`` and ``run`` subcommands."""
    from ecp_rt.cli_daemon import board_options, cmd_run, log_and_mode_options, sim_plant_option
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
