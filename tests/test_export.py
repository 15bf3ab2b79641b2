"""``ecp-rt export``: every format round-trips the samples; the ECP layout; bad input."""

from __future__ import annotations

import csv
import io
import math
import re
from pathlib import Path

import numpy as np
import pytest

from ecp_rt.cli.main import main
from ecp_rt.hal.board import Units
from ecp_rt.log.export import COLUMNS, CSV_COLUMNS, ECP_COLUMNS, ECP_HEADER, FORMATS, _row
from ecp_rt.log.reader import open_log
from ecp_rt.log.runlog import logged_config
from ecp_rt.log.writer import McapLogger


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("export") / "run.mcap"
    assert main(["run", "--fast", "--duration", "1", "--log", str(path)]) == 0
    return path


def expected(path: Path) -> np.ndarray:
    """The log's samples as the export's columns, float64 (NaN where there is no set point);
    the columns checked by name against the samples' fields."""
    samples = list(open_log(path).samples())
    a = np.array([_row(s) for s in samples], dtype=np.float64)
    col = {c.name: a[:, j] for j, c in enumerate(COLUMNS)}
    by_field = {
        "t_host": [s.t_host_s for s in samples],
        "t_board": [s.t_board_s for s in samples],
        "seq": [s.seq for s in samples],
        "counts_2": [s.counts[1] for s in samples],
        "q_m_2": [s.q_m[1] for s in samples],
        "r_1": [s.r_m[0] for s in samples],
        "e_2": [s.e_m[1] for s in samples],
        "xi_1": [s.xi[0] for s in samples],
        "xi_5": [s.xi[4] for s in samples],
        "tau_d": [s.tau_d_n for s in samples],
        "tau": [s.tau_n for s in samples],
        "compute": [s.compute_us for s in samples],
        "status": [s.status for s in samples],
    }
    for name, values in by_field.items():
        np.testing.assert_array_equal(col[name], values, err_msg=name)
    return a


def export(log: Path, *args: str) -> int:
    return main(["export", str(log), *args])


def test_csv_round_trips_every_value(
    log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run.csv"
    assert export(log, "--format", "csv", "-o", str(out)) == 0
    want = expected(log)
    assert capsys.readouterr().out == f"wrote {len(want)} rows to {out}\n"
    rows = list(csv.reader(out.open()))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert {"r_2 [m]", "e_2 [m]", "xi_3 [m s]", "lateness [us]"} <= set(rows[0])
    got = np.array([[float(v) for v in row] for row in rows[1:]])
    np.testing.assert_array_equal(got, want)  # exact; NaN where NaN
    assert np.isnan(want[:, CSV_COLUMNS.index("r_2 [m]")]).any()  # the last sample has none
    integers = [j for j, c in enumerate(COLUMNS) if c.integer]
    assert all(re.fullmatch(r"-?\d+", row[j]) for row in rows[1:] for j in integers)
    # --csv is the same; '-' writes the same text to stdout
    assert export(log, "--csv", "-o", "-") == 0
    assert capsys.readouterr().out == out.read_text()


def test_parquet_round_trips_with_units_and_metadata(log: Path, tmp_path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = tmp_path / "run.parquet"
    assert export(log, "--format", "parquet", "-o", str(out)) == 0
    table = pq.read_table(out)
    assert tuple(table.column_names) == CSV_COLUMNS
    want = expected(log)
    for j, c in enumerate(COLUMNS):
        field = table.schema.field(c.label)
        assert field.type == (pa.int64() if c.integer else pa.float64())
        assert field.metadata[b"unit"].decode() == c.unit
        np.testing.assert_array_equal(table.column(j).to_numpy().astype(np.float64), want[:, j])
    meta = table.schema.metadata
    reader = open_log(log)
    assert meta[b"ecp-rt.truncated"] == b"false"
    import json

    for name, record in reader.metadata().items():
        assert json.loads(meta[f"ecp-rt.{name}".encode()]) == record
    assert b"ecp-rt.config" in meta and b"ecp-rt.run" in meta


def test_mat_loads_back_as_column_vectors_with_units(log: Path, tmp_path: Path) -> None:
    from scipy.io import loadmat

    out = tmp_path / "run.mat"
    assert export(log, "--format", "mat", "-o", str(out)) == 0
    m = loadmat(out, simplify_cells=True)
    raw = loadmat(out)  # as MATLAB sees it: N x 1 doubles
    want = expected(log)
    for j, c in enumerate(COLUMNS):
        assert re.fullmatch(r"[A-Za-z]\w{0,62}", c.name)  # a MATLAB identifier
        assert raw[c.name].shape == (len(want), 1) and raw[c.name].dtype == np.float64
        np.testing.assert_array_equal(raw[c.name][:, 0], want[:, j])
        assert m["units"][c.name] == (c.unit or "1") and m["description"][c.name]
    assert m["units"]["xi_3"] == "m s" and m["units"]["counts_1"] == "count"
    assert m["units"]["tau"] == "N" and m["units"]["lateness"] == "us"
    records = open_log(log).metadata()
    assert m["metadata"]["config"]["json"] == records["config"]["json"]
    assert set(m["metadata"]) >= {"config", "run"}


def read_ecp(text: str) -> tuple[list[str], np.ndarray]:
    """Read an ECP raw data file as ``readecp.m`` does: the column names from the line that
    holds ``Sample`` (two spaces or more apart), the rows between ``[`` and ``]`` as a MATLAB
    matrix literal (rows end in ``;``)."""
    assert text.count("[") == text.count("]") == text.count("Sample") == 1
    header = next(line for line in text.splitlines() if "Sample" in line)
    names = re.split(r" {2,}", header.strip())
    body = text[text.index("[") + 1 : text.index("]")]
    rows = [[float(v) for v in row.split()] for row in body.split(";")]  # NaN reads as NaN
    return names, np.array(rows)


def test_ecp_layout_columns_and_units(
    log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run.txt"
    assert export(log, "--format", "ecp", "-o", str(out)) == 0
    data = out.read_bytes()
    lines = data.split(b"\r\n")
    assert b"\n" not in data.replace(b"\r\n", b"") and lines[-1] == b""  # CR LF, every line
    assert lines[0].decode() == ECP_HEADER and lines[1] == b""
    assert lines[2].startswith(b"[    0    0.000 ") and lines[-2].endswith(b"]")
    assert all(line.endswith(b";") for line in lines[2:-2])
    assert {len(line) for line in lines[2:-1]} == {80}  # ECP's fixed widths

    names, a = read_ecp(data.decode())
    assert (
        tuple(names)
        == ECP_COLUMNS
        == (
            "Sample",
            "Time",
            "Commanded Pos",
            "Encoder 1 Pos",
            "Encoder 2 Pos",
            "Control Effort",
        )
    )
    # a MATLAB-style numeric reader: the two header lines skipped, the brackets as blanks
    text = data.decode().translate(str.maketrans("[];", "   "))
    np.testing.assert_array_equal(np.loadtxt(io.StringIO(text), skiprows=2), a)

    reader = open_log(log)
    samples = list(reader.samples())
    units = Units(logged_config(reader))
    assert a.shape == (len(samples), 6)
    s0 = samples[0]
    np.testing.assert_array_equal(a[:, 0], [s.seq - s0.seq for s in samples])
    np.testing.assert_array_equal(a[:, 0], np.arange(len(samples)))  # nothing dropped
    np.testing.assert_allclose(a[:, 1], [s.t_board_s - s0.t_board_s for s in samples], atol=5e-4)
    cmd = [
        units.m_to_counts((0.0, s.r_m[1]))[1] if math.isfinite(s.r_m[1]) else math.nan
        for s in samples
    ]
    np.testing.assert_array_equal(a[:, 2], cmd)  # cart 2's set point in counts
    assert np.isnan(a[-1, 2]) and np.isfinite(a[:-1, 2]).all()
    assert a[0, 2] == round(s0.r_m[1] * 226600.0) != 0  # the rig's 2266 counts/cm
    np.testing.assert_array_equal(a[:, 3:5], [s.counts for s in samples])
    np.testing.assert_allclose(a[:, 5], [s.tau_n for s in samples], atol=5e-5)  # N
    assert np.abs(a[:, 5]).max() > 0.1
    # '-' writes the same bytes to stdout
    capsys.readouterr()
    assert export(log, "--format", "ecp", "-o", "-") == 0
    assert capsys.readouterr().out.encode() == data


def test_default_outputs_and_overwrite(
    log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(log.read_bytes())
    for fmt, ext in FORMATS.items():
        assert export(copy, "--format", fmt) == 0
        assert copy.with_suffix(ext).stat().st_size > 1000
    assert [p.suffix for p in sorted(tmp_path.iterdir())] == sorted(
        [".mcap", ".csv", ".mat", ".parquet", ".txt"], key=lambda e: "copy" + e
    )
    capsys.readouterr()
    # an existing output is refused, left as it was, and replaced with --overwrite
    out = copy.with_suffix(".mat")
    out.write_bytes(b"mine")
    assert export(copy, "--format", "mat") == 4
    assert capsys.readouterr().err == f"ecp-rt: {out} exists; give --overwrite to replace it\n"
    assert out.read_bytes() == b"mine"
    assert export(copy, "--format", "mat", "--overwrite") == 0 and out.stat().st_size > 1000
    # never the log itself
    assert export(copy, "--format", "csv", "-o", str(copy), "--overwrite") == 4
    assert "is the log itself" in capsys.readouterr().err and open_log(copy).summary.samples


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_a_log_cut_short_exports_what_it_holds(
    fmt: str, log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cut = tmp_path / "cut.mcap"
    data = log.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    held = open_log(cut).summary.samples
    assert 0 < held < open_log(log).summary.samples
    assert export(cut, "--format", fmt) == 0
    out, err = capsys.readouterr()
    assert out == f"wrote {held} rows to {cut.with_suffix(FORMATS[fmt])}\n"
    assert err.startswith(f"ecp-rt: note: exported {held} rows (the log was cut short: "), err


def test_bad_input_is_one_clear_line(
    log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def fails(code: int, needle: str, *args: str) -> None:
        assert main(["export", *args]) == code
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("ecp-rt: ") and needle in err, err

    fails(4, "does not exist", str(tmp_path / "missing.mcap"))
    text = tmp_path / "notes.mcap"
    text.write_text("not a log\n")
    fails(4, "is not an MCAP file", str(text), "--format", "parquet")
    for fmt in FORMATS:
        fails(4, "cannot write", str(log), "--format", fmt, "-o", str(tmp_path / "no" / "x"))
        fails(4, "cannot write", str(log), "--format", fmt, "-o", str(tmp_path), "--overwrite")
    for fmt in ("mat", "parquet"):
        fails(2, "binary", str(log), "--format", fmt, "-o", "-")
    assert list(tmp_path.iterdir()) == [text]  # no output left behind
    # ecp needs the log's configuration (the encoder scale): a log without one is refused
    bare = tmp_path / "bare.mcap"
    with McapLogger(bare) as logger:
        logger.log_sample(open_log(log).samples().__next__())
    fails(4, "has no 'config' metadata record", str(bare), "--format", "ecp")
    assert not bare.with_suffix(".txt").exists()
    # argparse: an unknown format, or two formats at once
    for args in (["--format", "hdf5"], ["--csv", "--format", "mat"]):
        with pytest.raises(SystemExit) as e:
            main(["export", str(log), *args])
        assert e.value.code == 2
    assert "invalid choice: 'hdf5'" in capsys.readouterr().err


def test_every_nth_sample_in_every_format(log: Path, tmp_path: Path) -> None:
    import pyarrow.parquet as pq
    from scipy.io import loadmat

    want = expected(log)[::7]  # the first sample, then every 7th
    seq = COLUMNS.index(next(c for c in COLUMNS if c.name == "seq"))
    for fmt in FORMATS:
        out = tmp_path / f"every.{fmt}"
        assert export(log, "--format", fmt, "-o", str(out), "--every", "7") == 0
        if fmt == "csv":
            got = np.array([[float(v) for v in r] for r in list(csv.reader(out.open()))[1:]])
            np.testing.assert_array_equal(got, want)
        elif fmt == "parquet":
            assert pq.read_table(out).column("seq").to_pylist() == want[:, seq].tolist()
        elif fmt == "mat":
            np.testing.assert_array_equal(loadmat(out)["seq"][:, 0], want[:, seq])
        else:  # ECP: the sample numbers keep their gaps, so that Sample * Ts is still the time
            rows = out.read_text().splitlines()[2:]
            samples = [int(r.strip("[ ").split()[0]) for r in rows]
            assert samples == [int(v - want[0, seq]) for v in want[:, seq]]
    with pytest.raises(SystemExit):
        main(["export", str(log), "--every", "0"])
