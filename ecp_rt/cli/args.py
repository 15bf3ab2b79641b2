"""Argument types and output helpers shared by the ecp-rt and ecp-hil command lines."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

from ecp_rt.errors import OutputError
from ecp_rt.jsonable import jsonable

EPILOG_UNITS = (
    "Units are SI throughout (m, s, N). Configuration: ecp-rt config --defaults prints "
    "every key with its unit."
)


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    value = _number(text)
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def factor_above_one(text: str) -> float:
    """argparse type: a finite number > 1 (a multiple of a minimum, e.g. of gamma_min)."""
    value = _number(text)
    if not (value > 1 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(
            f"must be a number > 1 (a multiple of gamma_min), got {text}"
        )
    return value


def nonnegative_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    value = _number(text)
    if not (value >= 0.0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text}")
    return value


def print_json(obj: Any) -> None:
    """One indented strict-JSON object on stdout."""
    json.dump(jsonable(obj), sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")


def positive_int(text: str) -> int:
    """argparse type: a whole number from 1."""
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number from 1, got {text!r}")
    return n


def check_output_file(path: str | os.PathLike[str], what: str, overwrite: bool = False) -> Path:
    """Refuse an output file that cannot be written before the work that fills it begins.

    Raises :class:`~ecp_rt.errors.OutputError` (exit 4), naming ``what`` (e.g. ``"the report"``),
    for a directory, a missing or unwritable directory, a file that cannot be written, or an
    existing file without ``overwrite`` (the same policy for every command's output). Nothing is
    changed: an existing file is opened for appending, not truncated, and a file made to try is
    removed again. Returns the path.
    """
    target = Path(path)
    if target.is_dir():
        raise OutputError(f"cannot write {what} {target}: it is a directory")
    if os.path.lexists(target) and not overwrite:  # every command's policy: kept unless asked
        raise OutputError(f"{target} exists; give --overwrite to replace it")
    try:
        if os.path.lexists(target):
            with open(target, "ab"):
                pass
        else:
            with open(target, "xb"):
                pass
            target.unlink()
    except OSError as e:
        raise OutputError(f"cannot write {what} {target}: {e.strerror or e}") from None
    return target
