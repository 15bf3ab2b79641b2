"""The daemon's commands: ``ecp-rt run | status | zero | replay | plot`` (added to ``ecp-rt`` by
:func:`add_commands`)."""

from __future__ import annotations

import argparse
import math
import signal
import sys
from typing import Any

from ecp_rt.cli.args import EPILOG_UNITS as _EPILOG_UNITS
from ecp_rt.cli.args import board_options, log_and_mode_options, sim_plant_option
from ecp_rt.cli.args import positive_float as _positive_float
from ecp_rt.cli.args import print_json as _print_json
from ecp_rt.control.registry import CONTROLLERS
from ecp_rt.plant.scenarios import SCENARIOS


def _us(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.0f} us"


# ---- run --------------------------------------------------------------------------------------


def _run_epilog() -> str:
    from ecp_rt.cli.exit_codes import RUN_EXIT_CODES

    codes = "\n".join(f"  {code:3d}  {text}" for code, text in RUN_EXIT_CODES.items())
    return f"""\
modes:
  (default)   real time on the host's monotonic clock, normal scheduling
  --realtime  real time plus mlockall (loop.lock_memory), SCHED_FIFO (loop.sched_fifo_priority,
              default 49), CPU pinning (loop.cpu_affinity) and no deep CPU idle states
              (loop.cpu_dma_latency_us); each falls back with a warning when not permitted
  (both real-time modes set 1 ns timer slack, Python's GIL switch interval to
  loop.gil_switch_interval_us, and one BLAS thread)
  --fast      sim only: a virtual clock, as fast as the CPU allows; the same loop and controller
  code

The board's sample clock paces the loop; tick k is due at t0 + k/rate. A tick that writes its force
after the next sample is due is an overrun; loop.max_consecutive_overruns in a row stop the run.
SIGINT (Ctrl-C) and SIGTERM stop cleanly: zero force, amplifier disabled, log finished. So does
every other way out. A live status line goes to stderr when stdout is a terminal (not with --json).

references (--reference, cart 2's path as offsets from setpoint.qdo; SI units, named in the keys;
it starts when the soft start, controller.setpoint_ramp_s, ends; checked against the travel and
the force limit before the board is opened):
  step:size_m=0.01,dwell_s=2,reps=3[,rise_s=0.2]   to size, dwell, back, dwell; reps times
  ramp:size_m=0.01,speed_m_s=0.02,dwell_s=1,reps=2  to size at speed, dwell, back, dwell
  sine:amplitude_m=0.005,freq_hz=0.5,cycles=5
  chirp:amplitude_m=0.005,f0_hz=0.2,f1_hz=2,duration_s=20
  pwl:file=path.csv                                  rows of time_s, offset_m, from time 0

exit codes:
{codes}

{_EPILOG_UNITS}"""


def with_exit_code(summary: dict[str, Any], code: int) -> dict[str, Any]:
    """A run's JSON summary with its exit code (after ``stop_kind``), as ``ecp-rt run`` prints
    it."""
    out: dict[str, Any] = {}
    for key, value in summary.items():
        out[key] = value
        if key == "stop_kind":
            out["exit_code"] = code
    return out


def cmd_run(args: argparse.Namespace) -> int:
    """``ecp-rt run``: the daemon (see :mod:`ecp_rt.runtime.run`)."""
    from ecp_rt.runtime.stop import StopFlag, install_signal_handlers

    flag = StopFlag()
    # before the heavy imports: a signal while starting is a clean stop too
    install_signal_handlers(flag)
    from ecp_rt.cli.exit_codes import run_exit_code
    from ecp_rt.runtime.run import RunOptions, default_log_path, run_daemon

    mode = "fast" if args.fast else "realtime" if args.realtime else "normal"
    default_log = args.log is None and not args.no_log
    name = getattr(args, "experiment", None)  # `ecp-rt identify run EXPERIMENT`
    label, duration, plan = args.backend, args.duration, None
    if name is not None:
        from ecp_rt.ident.experiments import experiment, experiment_plan

        plan = experiment_plan(name, args.added_mass_kg)
        label = f"{plan.label}-{args.backend}"
        duration = experiment(name).max_duration_s + 1.0  # the experiment's time limit
    opts = RunOptions(
        backend=args.backend,
        config=args.config,
        duration_s=duration,
        rate_hz=args.rate,
        log_path=str(default_log_path(label)) if default_log else args.log,
        make_log_dir=default_log,
        overwrite=args.overwrite,
        mode=mode,
        controller=args.controller,
        scenario=args.scenario,
        port=args.port,
        sim_plant=args.sim_plant,
        plan=plan,
        reference=getattr(args, "reference", None),
        command_line=list(sys.argv),
    )
    status = sys.stderr if (sys.stdout.isatty() and not args.json) else None
    summary = run_daemon(opts, status_stream=status, stop_flag=flag)
    code = run_exit_code(summary)
    d = with_exit_code(summary.data, code)
    if args.json:
        _print_json(d)
    elif d["error"] is None:  # (a run that never started has only its error line, on stderr)
        print(f"stop       {d['stop_reason']}")
        print(
            f"samples    {d['samples']} ({d['control_ticks']} control ticks, "
            f"{d['board_time_s']:.3f} s of board time, "
            f"{d['loop_wall_s']:.3f} s wall)"
        )
        lat, cmp_ = d["lateness_us"], d["compute_us"]
        print(
            f"lateness   p50 {_us(lat['p50'])}, p99 {_us(lat['p99'])}, max {_us(lat['max'])}; "
            f"overruns {d['overruns']}"
        )
        print(f"compute    p50 {_us(cmp_['p50'])}, p99 {_us(cmp_['p99'])}, max {_us(cmp_['max'])}")
        fe = d["final_error_m"]
        where = "encoder reading at the last control tick"
        if d["backend"] == "sim":  # why it is not `ecp-rt sim`'s figure (see its --help)
            where += "; ecp-rt sim reports the true state, control from sample 0"
        print(f"final |x4| {'-' if fe is None else f'{fe * 1e3:.4g} mm ({where})'}")
        if d["log_path"] is not None:
            print(
                f"log        {d['log_path']}: {d['log_written']} samples, {d['log_dropped']} "
                "dropped"
            )
        confirmed = d["board_disabled"]
        state = (
            "disabled, zero force (confirmed by its last sample)"
            if confirmed
            else "NOT confirmed disabled"
        )
        print(f"board      {state}")
    if code not in (0, 130, 143):
        what = d["error"] or d["log_error"] or d["stop_reason"]
        print(f"ecp-rt: {'run stopped: ' if d['error'] is None else ''}{what}", file=sys.stderr)
    return code


# ---- replay -----------------------------------------------------------------------------------


def cmd_replay(args: argparse.Namespace) -> int:
    """``ecp-rt replay``: re-run the controller on a log and compare the forces."""
    from ecp_rt.log.replay import replay

    res = replay(args.log, args.config, args.controller, keep_signals=args.plot is not None)
    out = res.as_dict()
    if args.plot is not None:
        from ecp_rt.cli.log_figures import plot_replay

        out["plots"] = [str(p) for p in plot_replay(res, args.plot)]
    if args.json:
        _print_json(out)
        return 0
    print(
        f"replayed   {res.samples} samples of {res.log_path} with {res.controller} "
        f"({res.config_source}; design: {res.design_source})"
    )
    print(
        f"force diff max {res.max_abs_force_diff_n:.6g} N, mean {res.mean_abs_force_diff_n:.6g} N, "
        f"rms {res.rms_force_diff_n:.6g} N"
        + (
            f" (largest at t = {res.max_diff_t_board_s:.3f} s)"
            if res.max_abs_force_diff_n > 0
            else ""
        )
    )
    print(
        f"peak force logged {res.logged_peak_force_n:.4g} N, replayed "
        f"{res.replayed_peak_force_n:.4g} N"
    )
    print(
        "result     "
        + (
            "bit-exact: the replayed forces equal the logged ones"
            if res.exact
            else "the replayed forces differ"
        )
    )
    for note in res.notes:
        print(f"note       {note}")
    for p in out.get("plots", []):
        print(f"wrote      {p}")
    return 0


# ---- plot --------------------------------------------------------------------------------------


def cmd_plot(args: argparse.Namespace) -> int:
    """``ecp-rt plot``: paper-style figures of a run log."""
    from ecp_rt.cli.log_figures import plot_log

    figures = plot_log(args.log, args.out)
    for note in figures.notes:
        print(f"ecp-rt: note: {note}", file=sys.stderr)
    for f in figures.files:
        print(f)
    return 0


# ---- status and zero ---------------------------------------------------------------------------


def cmd_status(args: argparse.Namespace) -> int:
    """``ecp-rt status``: what the board is and reads, the amplifier disabled."""
    import json

    from ecp_rt.config import load_config
    from ecp_rt.hal.boardtools import BoardReport, board_status

    header = not args.json

    def show(r: BoardReport) -> None:
        nonlocal header
        if args.json:
            print(json.dumps(r.as_dict()), flush=True)
            return
        if header:
            header = False
            print(f"board      {r.board}")
            print(
                f"versions   protocol {r.protocol_version}, firmware {r.firmware_version}; "
                f"sampling at {r.sample_rate_hz:g} Hz"
            )
        q1, q2 = r.positions_m
        print(
            f"t {r.t_board_s:9.3f} s  cart 1 {q1 * 1e3:8.3f} mm  cart 2 {q2 * 1e3:8.3f} mm  counts "
            f"{r.counts[0]:7d} {r.counts[1]:7d}"
            f"  force {r.applied_force_n:6.3f} N  status {' '.join(r.status) or '-'}",
            flush=True,
        )

    def terminate(signum: int, frame: object) -> None:
        raise KeyboardInterrupt  # SIGTERM ends a --watch like Ctrl-C: the board is closed properly

    signal.signal(signal.SIGTERM, terminate)
    board_status(
        load_config(args.config), args.backend, args.port, watch_s=args.watch, on_report=show
    )
    return 0


def cmd_zero(args: argparse.Namespace) -> int:
    """``ecp-rt zero``: the carts' present positions become the encoder origin."""
    from ecp_rt.config import load_config
    from ecp_rt.hal.boardtools import zero_encoders

    res = zero_encoders(load_config(args.config), args.backend, args.port, args.carts)
    if args.json:
        _print_json(res.as_dict())
        return 0
    print(f"board      {res.board}")
    print(f"zeroed     cart(s) {res.carts}: counts {res.counts_before} -> {res.counts_after}")
    q1, q2 = res.positions_after_m
    print(f"positions  cart 1 {q1 * 1e3:.3f} mm, cart 2 {q2 * 1e3:.3f} mm (amplifier disabled)")
    return 0


# ---- parser -----------------------------------------------------------------------------------


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``run``, ``status``, ``zero``, ``replay`` and ``plot`` subcommands to ``ecp-rt``."""
    fmt = argparse.RawDescriptionHelpFormatter

    p = subparsers.add_parser(
        "run",
        help="run the controller daemon against a board (sim, serial or CAN)",
        epilog=_run_epilog(),
        formatter_class=fmt,
        description="Regulate the ECP-210 two-cart plant: read each board sample, check it, step "
        "the "
        "controller, write the force, log the sample to MCAP. Runs until --duration or "
        "SIGINT/SIGTERM.",
    )
    board_options(p)
    p.add_argument(
        "--duration",
        type=_positive_float,
        metavar="S",
        help="stop after S seconds of board time (default: run until stopped)",
    )
    p.add_argument(
        "--rate",
        type=_positive_float,
        metavar="HZ",
        help="control and sample rate, overrides loop.rate_hz",
    )
    log_and_mode_options(p, "<backend>", "(needs --duration)")
    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default="hinf",
        help="hinf (paper, friction/backlash in the filter), hinf-nominal (linear filter), pid "
        "(tuned PID on cart 2) or pi-paper (the paper's PI) (default: hinf)",
    )
    p.add_argument(
        "--scenario",
        choices=sorted(SCENARIOS),
        help="sim only: external forces (default: unperturbed)",
    )
    sim_plant_option(p)
    p.add_argument(
        "--reference",
        metavar="SPEC",
        help="cart 2 follows this reference trajectory (step, ramp, sine, chirp, pwl: see below)",
    )
    p.add_argument(
        "--json", action="store_true", help="print the run summary as one JSON object on stdout"
    )
    p.set_defaults(func=cmd_run)

    p = subparsers.add_parser(
        "status",
        help="what the board is and reads: versions, counts, positions, status bits",
        formatter_class=fmt,
        description="Open the board with the amplifier disabled and report its versions, sample "
        "rate, encoder "
        "counts, positions and status bits; with --watch keep reporting (10 per second), e.g. to "
        "check that "
        "each encoder counts up when its cart is pushed by hand toward +, and that the limit "
        "switches show.",
        epilog="exit codes: 0 reported (also after Ctrl-C with --watch), 2 bad config or "
        "arguments, 5 board unreachable.\n" + _EPILOG_UNITS,
    )
    board_options(p)
    p.add_argument(
        "--watch",
        type=_positive_float,
        nargs="?",
        const=math.inf,
        default=0.0,
        metavar="S",
        help="keep reporting for S seconds (no S: until Ctrl-C)",
    )
    p.add_argument("--json", action="store_true", help="one JSON object per report, one per line")
    p.set_defaults(func=cmd_status)

    p = subparsers.add_parser(
        "zero",
        help="make the carts' present positions the board's encoder origin",
        formatter_class=fmt,
        description="Set the interface board's encoder counts to zero where the carts are now. "
        "Travel limits "
        "and set points are positions from this origin. Put the carts at their reference positions "
        "by hand "
        "first; the amplifier stays disabled throughout. The board keeps the origin until reset or "
        "power-down.",
        epilog="exit codes: 0 zeroed, 2 bad config or arguments, 5 board unreachable, refused, or "
        "carts moving.",
    )
    board_options(p, sim=False)
    p.add_argument(
        "--carts",
        choices=("1", "2", "both"),
        default="both",
        help="which encoders to zero (default: both)",
    )
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=cmd_zero)

    p = subparsers.add_parser(
        "replay",
        help="re-run the controller on a log's measurements and compare the forces",
        formatter_class=fmt,
        description="Re-run the filter and controller on the encoder counts of a run log. With the "
        "logged "
        "configuration the controller is rebuilt from the logged design and reproduces the logged "
        "force "
        "exactly (max_abs_force_diff_n = 0.0); with --config/--controller it shows what another "
        "controller "
        "would have commanded on the same measurements.",
        epilog="exit codes: 0 replayed (whatever the difference), 2 bad config, 3 design failed, 4 "
        "log unreadable.\n" + _EPILOG_UNITS,
    )
    p.add_argument("log", metavar="F.mcap", help="run log written by ecp-rt run --log")
    p.add_argument(
        "--config", metavar="G", help="replay with this configuration instead of the logged one"
    )
    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        help="replay with this controller (default: the logged one)",
    )
    p.add_argument(
        "--plot",
        metavar="DIR",
        help="also write figures of the logged against the replayed run into DIR",
    )
    p.add_argument("--json", action="store_true", help="print the comparison as one JSON object")
    p.set_defaults(func=cmd_replay)

    p = subparsers.add_parser(
        "plot",
        help="paper-style figures (errors, velocity estimates, force) of a run log",
        formatter_class=fmt,
        description="Write the paper-style PNG figures (position errors x1, x4; estimated "
        "velocities; "
        "control force) of any run log, also one cut short.",
        epilog="exit codes: 0 written, 4 log unreadable or without samples, or directory not "
        "writable.",
    )
    p.add_argument("log", metavar="F.mcap", help="run log")
    p.add_argument(
        "-o",
        "--out",
        metavar="DIR",
        required=True,
        help="directory for the PNG files (created if needed)",
    )
    p.set_defaults(func=cmd_plot)
