"""``ecp-rt export``: a run log's samples in formats other tools read (:mod:`ecp_rt.log.export`)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

EPILOG = """\
formats (one row per logged sample; SI units unless stated):
  csv      header with units ("t_host [s]", "counts_1 [count]", "lateness [us]"), floats at
           full precision: times, counts, positions, set points r and errors e [m], filter
           states xi_1..xi_5 [m, m/s, m s, m, m/s], forces [N], lateness, compute [us], status
  parquet  the CSV's columns (float64, integers int64), each field with its unit and
           description; the log's metadata records as key-value metadata (ecp-rt.<record>)
  mat      MATLAB v5: one N x 1 double per signal (t_host, counts_1, q_m_1, r_2, tau, ...),
           structs units and description (signal -> text), metadata (the log's records)
  ecp      ECP Executive's "Export Raw Data" text layout, read unchanged by lab scripts such
           as readecp.m: Sample, Time [s], Commanded Pos (cart 2's set point) [counts],
           Encoder 1 Pos, Encoder 2 Pos [counts], Control Effort [N] (ECP writes volts; ecp-rt
           has no volts calibration); counts from the log's own encoder scale

A log cut short exports what it holds, and says so on stderr.

exit codes: 0 written; 2 bad arguments ('-' with mat or parquet); 4 log unreadable (or without
its configuration, for ecp), output exists without --overwrite, or output not writable."""


def cmd_export(args: argparse.Namespace) -> int:
    """``ecp-rt export``: a run log's samples as CSV, Parquet, MATLAB or ECP raw data."""
    from ecp_rt.errors import OutputError, UsageError
    from ecp_rt.log.export import FORMATS, TEXT_FORMATS, export
    from ecp_rt.log.reader import open_log

    fmt = args.format
    if args.out == "-" and fmt not in TEXT_FORMATS:
        raise UsageError(f"the {fmt} format is binary: give a file with -o, not '-' (stdout)")
    reader = open_log(args.log)
    if args.out == "-":
        try:
            n = export(reader, fmt, sys.stdout, every=args.every)
            sys.stdout.flush()
        except BrokenPipeError:  # the reader stopped early (`| head`): no traceback, no note
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 0
    else:
        out = Path(args.out) if args.out else Path(args.log).with_suffix(FORMATS[fmt])
        if out.exists() and out.samefile(args.log):
            raise OutputError(f"{out} is the log itself; give another output with -o")
        n = export(reader, fmt, out, overwrite=args.overwrite, every=args.every)
        print(f"wrote {n} rows to {out}")
    if reader.truncated or n == 0:
        cut = f" (the log was cut short: {reader.summary.problem})" if reader.truncated else ""
        print(f"ecp-rt: note: exported {n} rows{cut}", file=sys.stderr)
    return 0


def add_command(subparsers: argparse._SubParsersAction) -> None:
    """Add ``ecp-rt export``."""
    from ecp_rt.cli.args import positive_int
    from ecp_rt.log.export import FORMATS

    p = subparsers.add_parser(
        "export",
        help="export a run log's samples (CSV, Parquet, MATLAB .mat, ECP raw data)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Write one row per logged sample in a format that spreadsheets, data "
        "frames,\nMATLAB or ECP lab scripts read.",
        epilog=EPILOG,
    )
    p.add_argument("log", metavar="F.mcap", help="run log")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--format",
        choices=list(FORMATS),
        default="csv",
        help="output format (default csv; see below)",
    )
    g.add_argument(
        "--csv", dest="format", action="store_const", const="csv", help="same as --format csv"
    )
    p.add_argument(
        "-o",
        "--out",
        metavar="OUT",
        help="output file, '-' for stdout (csv and ecp only); default: the log's name with "
        + ", ".join(f"{ext} ({fmt})" for fmt, ext in FORMATS.items()),
    )
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.add_argument(
        "--every",
        type=positive_int,
        default=1,
        metavar="N",
        help="keep every N-th sample, from the first (as ECP Executive's sampling setting; "
        "readecp.m reads at most 15000 rows: --every 5 keeps 75 s of a 1 kHz run)",
    )
    p.set_defaults(func=cmd_export)
