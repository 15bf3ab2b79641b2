"""A run log's samples written in the formats other tools read: CSV, Parquet, MATLAB v5, ECP.

Every format holds one row (or one element of each column) per logged sample, in log order. The
signals and their units are :data:`COLUMNS`; all are SI but the counts, lateness and compute time
(us) and the status bits. The text formats and Parquet stream the log; ``.mat`` builds one float64
array per signal (8 bytes a sample each, about 0.66 GB for an hour at 1 kHz), because
:func:`scipy.io.savemat` writes whole arrays.

- ``csv``: a header with units (``t_host [s]``), floats at full precision (``repr``: they read
  back bit for bit), integers as integers, NaN where a sample has no set point.
- ``parquet``: the CSV's column names; float64 for floats, int64 for integers; each field's unit
  and description as field metadata; the log's metadata records as key-value metadata
  (``ecp-rt.<record>``: the record as JSON).
- ``mat``: one N x 1 double per signal named as the CSV column without its unit (``t_host``,
  ``counts_1``, ``xi_3``), a ``units`` and a ``description`` struct (field -> string), and
  ``metadata``: a struct of the log's records, each a struct of strings.
- ``ecp``: the layout of ECP Executive's "Export Raw Data" text file, so lab scripts written for
  it (``readecp.m``) read it unchanged. See :func:`to_ecp` for the layout, its units and the
  evidence for it.
"""

from __future__ import annotations

import contextlib
import csv
import itertools
import json
import math
import os
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from ecp_rt.errors import OutputError
from ecp_rt.log.reader import LogReader
from ecp_rt.runtime.sample import Sample

__all__ = [
    "COLUMNS",
    "CSV_COLUMNS",
    "ECP_COLUMNS",
    "FORMATS",
    "TEXT_FORMATS",
    "Column",
    "export",
    "to_csv",
    "to_ecp",
    "to_mat",
    "to_parquet",
]


@dataclass(frozen=True)
class Column:
    """One exported signal: its name, unit ('' for none), whether it is an integer, and what it
    is."""

    name: str
    unit: str
    integer: bool
    description: str

    @property
    def label(self) -> str:
        """The CSV and Parquet column name, the unit in brackets: ``t_host [s]``."""
        return f"{self.name} [{self.unit}]" if self.unit else self.name


COLUMNS: tuple[Column, ...] = (
    Column("t_host", "s", False, "host monotonic time of the tick"),
    Column("t_board", "s", False, "board sample clock"),
    Column("seq", "", True, "board sequence number (modulo 2^32)"),
    Column("counts_1", "count", True, "encoder counts of cart 1"),
    Column("counts_2", "count", True, "encoder counts of cart 2"),
    Column("q_m_1", "m", False, "measured position of cart 1"),
    Column("q_m_2", "m", False, "measured position of cart 2"),
    Column("r_1", "m", False, "set point of cart 1 at this tick (NaN: none)"),
    Column("r_2", "m", False, "set point of cart 2 at this tick (NaN: none)"),
    Column("e_1", "m", False, "error q_m_1 - r_1 of cart 1"),
    Column("e_2", "m", False, "error q_m_2 - r_2 of cart 2"),
    Column("xi_1", "m", False, "filter state x1"),
    Column("xi_2", "m/s", False, "filter state x2"),
    Column("xi_3", "m s", False, "filter state x3"),
    Column("xi_4", "m", False, "filter state x4"),
    Column("xi_5", "m/s", False, "filter state x5"),
    Column("tau_d", "N", False, "regulator force tau_d"),
    Column("u", "N", False, "attenuator force u"),
    Column("tau_cmd", "N", False, "commanded force tau_d + u"),
    Column("tau", "N", False, "saturated force sent to the board"),
    Column("lateness", "us", False, "lateness of the tick against its deadline"),
    Column("compute", "us", False, "compute time of the tick"),
    Column("status", "", True, "board status bits (ecp_rt.hal.board.Status)"),
)
CSV_COLUMNS: tuple[str, ...] = tuple(c.label for c in COLUMNS)

FORMATS: dict[str, str] = {"csv": ".csv", "mat": ".mat", "parquet": ".parquet", "ecp": ".txt"}
"""Export formats and the extension of their default output file."""
TEXT_FORMATS = frozenset({"csv", "ecp"})
"""The formats that can go to a text stream (stdout)."""

BATCH_ROWS = 65536  # samples per Parquet row group and per .mat fill step


def _row(s: Sample) -> tuple[float | int, ...]:
    """A sample's values in the order of :data:`COLUMNS` (``s[:3]``: the times and seq,
    ``s[7:]``: the forces, timings and status)."""
    return (*s[:3], *s.counts, *s.q_m, *s.r_m, *s.e_m, *s.xi, *s[7:])


def _num(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else str(float(x))


@contextlib.contextmanager
def _output(
    out: str | os.PathLike[str], *, overwrite: bool, binary: bool, what: str
) -> Iterator[IO[Any]]:
    """``out`` opened for writing: refused if it exists unless ``overwrite``; removed again if the
    export fails half-way. Every OSError becomes an :class:`OutputError`."""
    path = Path(out)
    if path.is_dir():
        raise OutputError(f"cannot write {what} file {path}: it is a directory")
    mode = ("w" if overwrite else "x") + ("b" if binary else "")
    try:
        f = open(path, mode) if binary else open(path, mode, newline="", encoding="utf-8")
    except FileExistsError:
        raise OutputError(f"{path} exists; give --overwrite to replace it") from None
    except OSError as e:
        raise OutputError(f"cannot write {what} file {path}: {e.strerror or e}") from None
    try:
        with f:
            yield f
    except BaseException as e:
        with contextlib.suppress(OSError):
            path.unlink()
        if isinstance(e, OSError):
            raise OutputError(f"cannot write {what} file {path}: {e.strerror or e}") from None
        raise


def _samples(reader: LogReader, every: int) -> Iterator[Sample]:
    """The log's samples, every ``every``-th from the first (ECP Executive's "every N")."""
    if not (isinstance(every, int) and every >= 1):
        raise ValueError(f"every must be a whole number >= 1, got {every!r}")
    return itertools.islice(reader.samples(), 0, None, every)


def _to_text(
    reader: LogReader,
    out: str | os.PathLike[str] | IO[str],
    write: Callable[[Iterator[Sample], IO[str]], int],
    what: str,
    overwrite: bool,
    every: int,
) -> int:
    samples = _samples(reader, every)
    if isinstance(out, (str, os.PathLike)):
        with _output(out, overwrite=overwrite, binary=False, what=what) as f:
            return write(samples, f)
    return write(samples, out)


# ---- CSV ----------------------------------------------------------------------------------------


def to_csv(
    reader: LogReader,
    out: str | os.PathLike[str] | IO[str],
    *,
    overwrite: bool = False,
    every: int = 1,
) -> int:
    """Write one CSV row per sample (every ``every``-th): the header :data:`CSV_COLUMNS` (units
    in brackets), floats at full precision (they read back bit for bit). ``out`` is a path
    (refused if it exists unless ``overwrite``) or a text stream. Returns the rows written."""
    return _to_text(reader, out, _write_csv, "CSV", overwrite, every)


def _write_csv(samples: Iterator[Sample], out: IO[str]) -> int:
    w = csv.writer(out, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    n = 0
    for s in samples:
        w.writerow([str(v) if c.integer else _num(v) for c, v in zip(COLUMNS, _row(s))])
        n += 1
    return n


# ---- ECP Executive's raw data ------------------------------------------------------------------

ECP_HEADER = " Sample   Time     Commanded Pos   Encoder 1 Pos   Encoder 2 Pos   Control Effort"
ECP_COLUMNS: tuple[str, ...] = tuple(re.split(r" {2,}", ECP_HEADER.strip()))
"""The column names of the ECP layout, as ECP Executive writes them (two spaces or more apart)."""
ECP_NEWLINE = "\r\n"  # ECP Executive is a Windows program; readecp.m splits lines at CR


def to_ecp(
    reader: LogReader,
    out: str | os.PathLike[str] | IO[str],
    *,
    overwrite: bool = False,
    every: int = 1,
) -> int:
    """Write the samples in the layout of ECP Executive's "Export Raw Data" text file.

    The layout (evidence: raw data files exported by ECP Executive for an ECP Model 210 and the
    reader ``readecp.m`` that UCSD's MAE171A lab scripts use on them, both public in
    https://github.com/Parker-Knopf/MAE171A, e.g. ``Controls/readecp.m`` and
    ``Controls/Data/Open_Loop/DOF2_en12_input1_test4.csv``):

    - line 1 the column names, two spaces or more apart (``readecp.m`` finds the line by the word
      ``Sample`` and splits the names at two spaces); line 2 empty;
    - then the rows as one MATLAB matrix literal: ``[`` before the first row, ``;`` after every
      row but the last, ``]`` after the last; the file holds no other ``[``, ``]`` or ``Sample``
      (``readecp.m`` refuses a file with more than one);
    - fixed-width columns as ECP writes them: sample ``%5d``, time ``%9.3f``, the positions
      ``%16d``, control effort ``%16.4f``; lines end in CR LF.

    The columns and their units:

    - ``Sample``: the board's sample number from the first logged sample (``seq`` minus the
      first ``seq``): 0, 1, 2, ... one per control tick, with gaps where the logger dropped
      samples, so that ``Sample * Ts`` stays the time.
    - ``Time`` [s]: board time from the first logged sample (``t_board`` minus the first), three
      decimals as ECP writes (more above 1 kHz, so that every tick keeps its own time).
    - ``Commanded Pos`` [encoder counts]: cart 2's set point ``r_2``, converted to the nearest
      count with the encoder scale of the log's own configuration (:class:`ecp_rt.hal.board.Units`);
      ``NaN`` (a MATLAB literal) where the controller had none.
    - ``Encoder 1 Pos``, ``Encoder 2 Pos`` [encoder counts]: the logged counts of cart 1 and 2,
      as ECP reports positions.
    - ``Control Effort`` [N]: the force sent to the board (``tau``), four decimals. ECP
      Executive writes its control effort in volts, the amplifier's input (the same lab's
      ``maelab.m`` models it "measured in voltage"); ecp-rt commands the board in newtons and
      has no volts calibration, so a script that converts the effort from volts must not apply
      that gain to this column.

    ``out`` is a path (refused if it exists unless ``overwrite``) or a text stream (written with
    CR LF as given). Raises :class:`LogError` if the log has no configuration (its encoder scale
    is needed). Returns the number of rows written.
    """
    from ecp_rt.hal.board import Units
    from ecp_rt.log.runlog import logged_config

    cfg = logged_config(reader)
    units = Units(cfg)
    decimals = max(3, math.ceil(math.log10(cfg.rate_hz)))

    def write(samples: Iterator[Sample], f: IO[str]) -> int:
        return _write_ecp(samples, f, units, decimals)

    return _to_text(reader, out, write, "ECP", overwrite, every)


def _write_ecp(samples: Iterator[Sample], out: IO[str], units: Any, decimals: int) -> int:
    out.write(ECP_HEADER + ECP_NEWLINE + ECP_NEWLINE)
    width = 5 + decimals  # "%9.3f" without its separating space, wider with more decimals
    held: str | None = None  # a row is written once the next shows it is not the last
    seq0 = t0 = None
    n = 0
    for s in samples:
        if seq0 is None or t0 is None:
            seq0, t0 = s.seq, s.t_board_s
        r2 = s.r_m[1]
        cmd = str(units.m_to_counts((0.0, r2))[1]) if math.isfinite(r2) else "NaN"
        row = (
            f"{(s.seq - seq0) % (1 << 32):5d} {s.t_board_s - t0:{width}.{decimals}f}"
            f" {cmd:>15} {s.counts[0]:15d} {s.counts[1]:15d} {s.tau_n:15.4f}"
        )
        if held is not None:
            out.write(held + ";" + ECP_NEWLINE)
        held = ("[" if n == 0 else " ") + row
        n += 1
    out.write((held if held is not None else "[") + "]" + ECP_NEWLINE)
    return n


# ---- Parquet -------------------------------------------------------------------------------------


def _blocks(reader: LogReader, every: int, rows: int = BATCH_ROWS) -> Iterator[Any]:
    """The samples as float64 arrays of up to ``rows`` rows and one column per :data:`COLUMNS`
    (the integers, all below 2**53, exact), each array new."""
    import numpy as np

    block = np.empty((rows, len(COLUMNS)), dtype=np.float64)
    i = 0
    for s in _samples(reader, every):
        block[i] = _row(s)
        i += 1
        if i == rows:
            yield block
            block, i = np.empty_like(block), 0
    if i:
        yield block[:i]


def _metadata_json(reader: LogReader) -> dict[str, str]:
    """The log's metadata records, each as one JSON object, keyed ``ecp-rt.<record>``."""
    return {
        f"ecp-rt.{name}": json.dumps(record, sort_keys=True)
        for name, record in reader.metadata().items()
    }


def to_parquet(
    reader: LogReader, path: str | os.PathLike[str], *, overwrite: bool = False, every: int = 1
) -> int:
    """Write one Parquet row per sample (zstd, one row group per :data:`BATCH_ROWS` samples),
    the columns named :data:`CSV_COLUMNS`; each field carries its ``unit`` and ``description``,
    the file the log's metadata records (``ecp-rt.<record>``: JSON), ``ecp-rt.source`` (the log)
    and ``ecp-rt.truncated``. Returns the number of rows written."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    fields = [
        pa.field(
            c.label,
            pa.int64() if c.integer else pa.float64(),
            metadata={"unit": c.unit, "description": c.description},
        )
        for c in COLUMNS
    ]
    meta = {
        **_metadata_json(reader),
        "ecp-rt.source": str(reader.path),
        "ecp-rt.truncated": json.dumps(reader.truncated),
    }
    schema = pa.schema(fields, metadata=meta)
    n = 0
    with (
        _output(path, overwrite=overwrite, binary=True, what="Parquet") as f,
        pq.ParquetWriter(f, schema, compression="zstd") as w,
    ):
        for block in _blocks(reader, every):
            arrays = [
                pa.array(block[:, j].astype(np.int64) if c.integer else block[:, j])
                for j, c in enumerate(COLUMNS)
            ]
            w.write_batch(pa.record_batch(arrays, schema=schema))
            n += len(block)
    return n


# ---- MATLAB v5 -----------------------------------------------------------------------------------


def _mat_name(name: str) -> str:
    """``name`` as a MATLAB identifier: letters, digits, ``_``, a letter first, 63 at most."""
    ident = re.sub(r"\W", "_", name, flags=re.ASCII)
    return (ident if ident[:1].isalpha() else f"x{ident}")[:63]


def to_mat(
    reader: LogReader, path: str | os.PathLike[str], *, overwrite: bool = False, every: int = 1
) -> int:
    """Write a MATLAB v5 ``.mat`` file: one N x 1 double per signal of :data:`COLUMNS` (named
    ``t_host``, ``counts_1``, ...), the structs ``units`` and ``description`` (signal ->
    string; dimensionless signals have unit ``1``), and ``metadata``: a struct of the log's
    records, each a struct of strings. Returns the number of samples written."""
    import numpy as np
    from scipy.io import savemat

    rows = -(-reader.summary.samples // every)
    cols = np.empty((len(COLUMNS), rows), dtype=np.float64)
    n = 0
    for block in _blocks(reader, every):
        if n + len(block) > cols.shape[1]:  # more than the scan counted: grow
            cols = np.concatenate([cols, np.empty((len(COLUMNS), len(block)))], axis=1)
        cols[:, n : n + len(block)] = block.T
        n += len(block)
    mdict: dict[str, Any] = {c.name: cols[j, :n].reshape(-1, 1) for j, c in enumerate(COLUMNS)}
    mdict["units"] = {c.name: c.unit or "1" for c in COLUMNS}
    mdict["description"] = {c.name: c.description for c in COLUMNS}
    mdict["metadata"] = {
        _mat_name(name): {_mat_name(k): v for k, v in record.items()}
        for name, record in reader.metadata().items()
    }
    with _output(path, overwrite=overwrite, binary=True, what="MAT") as f:
        savemat(f, mdict, format="5", long_field_names=True, oned_as="column")
    return n


# ---- any format ----------------------------------------------------------------------------------


def export(
    reader: LogReader,
    fmt: str,
    out: str | os.PathLike[str] | IO[str],
    *,
    overwrite: bool = False,
    every: int = 1,
) -> int:
    """Write ``reader``'s samples (every ``every``-th) to ``out`` in format ``fmt`` (a key of
    :data:`FORMATS`; a text stream only for :data:`TEXT_FORMATS`). Returns the number of samples
    written."""
    from ecp_rt.errors import UsageError

    if fmt not in FORMATS:
        raise UsageError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if not isinstance(out, (str, os.PathLike)) and fmt not in TEXT_FORMATS:
        raise UsageError(f"the {fmt} format is binary: give an output file, not a stream")
    if fmt == "csv":
        return to_csv(reader, out, overwrite=overwrite, every=every)
    if fmt == "ecp":
        return to_ecp(reader, out, overwrite=overwrite, every=every)
    assert isinstance(out, (str, os.PathLike))
    return (to_mat if fmt == "mat" else to_parquet)(reader, out, overwrite=overwrite, every=every)
