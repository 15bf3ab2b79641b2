"""The points of a piecewise-linear reference from a CSV file: the standard library only, so
that ``ecp-rt ctl`` reads a ``pwl:file=PATH`` on the client's side (the service reads no files
for its clients) without loading the controllers' imports."""

from __future__ import annotations

import csv
from pathlib import Path

from ecp_rt.errors import UsageError

__all__ = ["PWL_PREFIX", "pwl_file_of", "read_pwl_points"]

PWL_PREFIX = "pwl:"


def read_pwl_points(path: str | Path) -> list[tuple[float, float]]:
    """``(time_s, offset_m)`` rows of a CSV file (a header line is allowed; ``#`` comments and
    blank lines are skipped); a :class:`UsageError` naming the file and line otherwise."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise UsageError(f"reference: cannot read pwl file {p}: {e.strerror or e}") from None
    points: list[tuple[float, float]] = []
    for n, row in enumerate(csv.reader(text.splitlines()), start=1):
        if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
            continue
        try:
            t, x = (float(v) for v in row)
        except ValueError:
            if not points and n == 1:
                continue  # a header line
            raise UsageError(
                f"reference: {p} line {n}: expected 'time_s, offset_m', got {','.join(row)!r}"
            ) from None
        points.append((t, x))
    return points


def pwl_file_of(text: str) -> str:
    """The PATH of a ``pwl:file=PATH`` reference; a :class:`UsageError` for another pwl text."""
    key, eq, value = text.strip().removeprefix(PWL_PREFIX).partition("=")
    if key.strip() != "file" or not eq or not value.strip():
        raise UsageError("reference: pwl takes one key, file=PATH (a CSV of time_s, offset_m)")
    return value.strip()
