"""``ecp-rt export``: a run log's samples in a file format other tools read."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def cmd_export(args: argparse.Namespace) -> int:
    """``ecp-rt export``: a run log's samples as CSV."""
    from ecp_rt.logread import open_log, to_csv

    reader = open_log(args.log)
    cut = f" (the log was cut short: {reader.summary.problem})" if reader.truncated else ""
    if args.out == "-":
        n = to_csv(reader, sys.stdout)
        if cut or n == 0:
            print(f"ecp-rt: note: exported {n} rows{cut}", file=sys.stderr)
        return 0
    out = Path(args.out) if args.out else Path(args.log).with_suffix(".csv")
    n = to_csv(reader, out)
    print(f"wrote {n} rows to {out}{cut}")
    return 0


def add_command(subparsers: argparse._SubParsersAction) -> None:
    """Add ``ecp-rt export``."""
    p = subparsers.add_parser(
        "export",
        help="export a run log's samples (CSV for spreadsheets)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="One CSV row per logged sample, a header with units, floats at full precision.",
        epilog="exit codes: 0 written, 4 log unreadable or output not writable.",
    )
    p.add_argument("log", metavar="F.mcap", help="run log")
    p.add_argument(
        "--csv", action="store_true", required=True, help="CSV output (the one format for now)"
    )
    p.add_argument(
        "-o",
        "--out",
        metavar="OUT",
        help="output file, '-' for stdout (default: the log's name with .csv)",
    )
    p.set_defaults(func=cmd_export)
