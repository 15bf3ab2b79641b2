"""`ecp-rt run` end to end on the sim backend: fast and real time, the log's content, signals,
SIGKILL, bad input."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import pytest

from ecp_rt.cli.main import main
from ecp_rt.config import PAPER_STRUCTURE, load_config
from ecp_rt.control.registry import make_controller
from ecp_rt.hal.board import Status
from ecp_rt.log.reader import open_log
from ecp_rt.log.replay import replay
from ecp_rt.log.runlog import logged_config
from ecp_rt.log.writer import McapLogger
from ecp_rt.plant.scenarios import SCENARIOS
from ecp_rt.plant.simulated import SimulatedPlant
from ecp_rt.runtime.run import default_log_path

# Real-time runs on a shared VM see host stalls of up to ~20 ms (20 missed deadlines at 1 kHz):
# these tests are about signals and logs, so they do not let the overrun policy end the run.
# rides over a loaded machine's scheduling gaps: no stop on overruns, a 0.5 s sim watchdog (the
# watchdog's own timing has tests of its own)
TOLERANT = "[loop]\nmax_consecutive_overruns = 100000\n[board]\nwatchdog_timeout_s = 0.5\n"


def run_cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, dict | str, str]:
    code = main(["run", *args, *([] if "--log" in args else ["--no-log"])])
    out, err = capsys.readouterr()
    return code, (json.loads(out) if "--json" in args else out), err


def ecp_rt(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "ecp_rt.cli.main", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


@pytest.fixture(scope="module")
def fast_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp("daemon") / "fast.mcap"
    code = main(
        [
            "run",
            "--fast",
            "--duration",
            "3",
            "--scenario",
            "perturbed",
            "--log",
            str(path),
            "--json",
        ]
    )
    assert code == 0
    return path, {}


def check_log(path: Path, summary: dict) -> None:
    """Exactly one sample per tick, contiguous seq, the metadata, the events, the safe end."""
    r = open_log(path)
    assert not r.truncated and r.summary.dropped == 0
    samples = list(r.samples())
    assert len(samples) == summary["samples"] == summary["log_written"]
    seqs = [s.seq for s in samples]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    ctl = samples[: summary["control_ticks"]]
    assert all(s.status & Status.ENABLED for s in ctl[1:])
    assert all(math.isfinite(s.tau_cmd_n) for s in ctl)
    # the set points the controller regulated to, and the errors to them, are in every sample
    cfg = logged_config(r)
    ramp = math.ceil(cfg.controller.setpoint_ramp_s * cfg.rate_hz)
    assert all(s.r_m[1] == cfg.qdo for s in ctl[ramp:])  # the soft start ends on the set point
    assert all(abs(s.r_m[0] - s.r_m[1] - (cfg.qdi - cfg.qdo)) <= cfg.plant.c for s in ctl)
    assert all(s.e_m == (s.q_m[0] - s.r_m[0], s.q_m[1] - s.r_m[1]) for s in ctl)
    assert all(math.isnan(v) for v in samples[-1].r_m)  # the controller did not run on it
    last = samples[-1]
    assert last.tau_n == 0.0 and not last.status & Status.ENABLED
    meta = r.metadata()
    assert {"config", "design", "run", "recording", "versions"} <= set(meta)
    assert json.loads(meta["config"]["json"]) == logged_config(r).data
    assert meta["run"]["backend"] == "sim" and json.loads(meta["run"]["command_line"])
    events = list(r.events())
    assert events[0].kind == "enable" and events[-1].kind == "shutdown"
    assert events[-1].detail["control_ticks"] == summary["control_ticks"]
    assert (
        events[-1].detail["reason"] == summary["stop_reason"]
        and events[-1].detail["board_disabled"] is True
    )


# ---- runs ----------------------------------------------------------------------------------------


def test_fast_run_json_summary_and_log(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "run.mcap"
    code, d, err = run_cli(
        capsys, "--fast", "--duration", "2", "--log", str(log), "--json", "--controller", "hinf"
    )
    assert code == 0 and err == ""
    for key in (
        "samples",
        "overruns",
        "lateness_us",
        "compute_us",
        "log_dropped",
        "log_path",
        "stop_reason",
        "final_error_m",
    ):
        assert key in d
    assert set(d["lateness_us"]) >= {"p50", "p99", "max"} and set(d["compute_us"]) >= {"p50", "p99"}
    assert (
        d["samples"] == 2001
        and d["control_ticks"] == 2000
        and d["overruns"] == 0
        and d["log_dropped"] == 0
    )
    assert d["lateness_us"] == {
        "p50": 0.0,
        "p99": 0.0,
        "max": 0.0,
    }  # virtual clock: exactly on time
    assert d["stop_kind"] == "duration" and d["board_disabled"] and d["log_path"] == str(log)
    assert d["speed_vs_real_time"] > 3
    check_log(log, d)


def test_fast_run_equals_the_closed_loop_simulation(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The daemon on the sim board is the plain closed loop, plant and controller stepped in turn.

    The loop's first tick is sample 1 (sample 0 is due at open, before the loop starts): the plant
    has one zero-force period before the controller's first step.
    """
    log = tmp_path / "hinf.mcap"
    code, _, _ = run_cli(
        capsys, "--fast", "--duration", "2", "--scenario", "perturbed", "--log", str(log), "--json"
    )
    assert code == 0
    cfg = load_config()
    plant = SimulatedPlant(cfg, disturbance=SCENARIOS["perturbed"].disturbance)
    ctl = make_controller("hinf", cfg)
    plant.step(0.0)
    forces = []
    for _ in range(2000):
        out = ctl.step(*plant.measure())
        forces.append(out.tau)
        plant.step(out.tau)
    logged = [s.tau_n for s in open_log(log).samples()][:2000]
    assert logged == forces


@pytest.mark.hardware_like
def test_real_time_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "tolerant.toml"
    cfg.write_text(TOLERANT)
    log = tmp_path / "rt.mcap"
    t0 = time.monotonic()
    code, d, _ = run_cli(
        capsys,
        "--duration",
        "1.5",
        "--config",
        str(cfg),
        "--log",
        str(log),
        "--json",
        "--scenario",
        "perturbed",
    )
    wall = time.monotonic() - t0
    assert code == 0 and d["control_ticks"] == 1500 and d["log_dropped"] == 0
    # paced by the board clock
    assert 1.5 <= wall < 5.0 and d["loop_wall_s"] == pytest.approx(1.5, abs=0.1)
    assert d["lateness_us"]["p50"] < 5000 and d["compute_us"]["p50"] > 0
    check_log(log, d)
    assert replay(log).max_abs_force_diff_n == 0.0


def test_human_summary(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_cli(capsys, "--fast", "--duration", "0.2", "--controller", "pi-paper")
    assert (
        code == 0
        and "stop       duration" in out
        and "lateness" in out
        and "disabled, zero force" in out
    )
    assert "final |x4| " in out and "encoder reading at the last control tick" in out
    assert "ecp-rt sim reports the true state" in out  # why the figure is not sim's
    assert err == ""  # no status line: stdout is not a terminal


@pytest.mark.hardware_like
def test_status_line_on_a_terminal(tmp_path: Path) -> None:
    """stdout a terminal: the status line (~10 Hz of wall time, on stderr); --json: none.

    Real time, so that the number of lines does not depend on how fast this machine simulates."""
    import pty

    cfg = tmp_path / "tolerant.toml"
    cfg.write_text(TOLERANT)
    run_0_6_s = [sys.executable, "-m", "ecp_rt.cli.main", "run", "--duration", "0.6", "--no-log"]
    for extra, want in (([], True), (["--json"], False)):
        master, slave = pty.openpty()
        proc = subprocess.Popen(
            [*run_0_6_s, "--config", str(cfg), *extra],
            stdout=slave,
            stderr=subprocess.PIPE,
        )
        os.close(slave)
        err = proc.communicate(timeout=60)[1].decode()  # bytes: keep the carriage returns
        try:
            while os.read(master, 65536):
                pass
        except OSError:
            pass
        os.close(master)
        assert proc.returncode == 0
        lines = [part for part in err.split("\r") if part.strip()]
        if want:
            assert len(lines) >= 3 and all(
                ("x4" in p and "force" in p and "lateness" in p and "overruns" in p) for p in lines
            )
        else:
            assert err == ""


@pytest.mark.parametrize(
    ("toml", "key"),
    [
        ("[setpoint]\nqdo = 0.5\n", "setpoint.qdo"),  # travel is +-0.1 m
        ("[safety]\ntravel_max_m = 0.025\n", "setpoint.qdo"),  # below qdo = 0.03 m
        ("[initial]\nx0 = [-0.03, 0.0, 0.0, 0.08, 0.0]\n", "initial.x0"),  # cart 2 at 0.11 m
        ("[safety]\ntravel_min_m = 0.2\n", "safety.travel_min_m"),  # above travel_max_m
    ],
)
def test_positions_outside_travel_are_refused_at_validation(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], toml: str, key: str
) -> None:
    """A set point or a simulated start outside the travel limits is a config error (exit 2, the
    key and the limits named), not a run that stops at t = 0."""
    cfg = tmp_path / "travel.toml"
    cfg.write_text(toml)
    code, d, err = run_cli(capsys, "--fast", "--duration", "1", "--config", str(cfg), "--json")
    assert code == 2 == d["exit_code"] and d["stop_kind"] == "config" and d["control_ticks"] == 0
    assert key in err and "travel" in err


def test_safety_stop_mid_run_on_the_sim_backend(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The sim board reports a cart at the travel limit mid-run: the same safe stop as on a real
    board (exit 6, the summary, the fault event), and no force on that sample or after it."""
    cfg = tmp_path / "travel.toml"
    # with the paper's controller structure, cart 2 heads for its set point at +0.03 m and
    # overshoots it by about 2.9 cm (docs/results.md)
    paper = "".join(
        f"[{section}]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in keys.items())
        for section, keys in PAPER_STRUCTURE.items()
    )
    cfg.write_text(paper + "[safety]\ntravel_max_m = 0.05\n")
    log = tmp_path / "run.mcap"
    code, d, _err = run_cli(
        capsys, "--fast", "--duration", "5", "--config", str(cfg), "--log", str(log), "--json"
    )
    assert code == 6 == d["exit_code"] and d["stop_kind"] == "travel" and d["board_disabled"], d
    assert 0 < d["control_ticks"] < 5000 and "travel" in d["stop_reason"]
    events = {e.kind: e.detail for e in open_log(log).events()}
    assert events["fault"]["kind"] == "travel" and events["shutdown"]["board_disabled"]
    after = [s for s in open_log(log).samples()][d["control_ticks"] :]
    assert after and all(s.tau_n == 0.0 and math.isnan(s.tau_cmd_n) for s in after)


# ---- signals and SIGKILL -------------------------------------------------------------------------


def wait_for_samples(
    path: Path, proc: subprocess.Popen, n: int = 300, timeout_s: float = 20.0
) -> None:
    """Wait until the log holds at least ``n`` samples on disk (in finished chunks)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        assert proc.poll() is None, proc.communicate()
        if path.exists() and path.stat().st_size > 4096:
            try:
                if open_log(path).summary.samples >= n:
                    return
            except Exception:
                pass
        time.sleep(0.1)
    raise AssertionError(f"{path} did not reach {n} samples")


@pytest.mark.hardware_like
@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_stops_cleanly(tmp_path: Path, sig: signal.Signals, code: int) -> None:
    cfg = tmp_path / "tolerant.toml"
    cfg.write_text(TOLERANT)
    log = tmp_path / "sig.mcap"
    proc = ecp_rt(
        "run", "--backend", "sim", "--realtime", "--config", str(cfg), "--log", str(log), "--json"
    )
    try:
        wait_for_samples(log, proc)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=20)
    finally:
        proc.kill()
    assert proc.returncode == code, err
    assert "Traceback" not in err
    d = json.loads(out)
    assert (
        d["stop_kind"] == "signal" and sig.name in d["stop_reason"] and d["board_disabled"] is True
    )
    check_log(log, d)
    events = list(open_log(log).events())
    assert events[-1].kind == "shutdown" and events[-1].detail["signal"] == int(sig)
    assert replay(log).max_abs_force_diff_n == 0.0


@pytest.mark.hardware_like
def test_sigkill_of_the_run_leaves_its_log_finished_by_the_writer(tmp_path: Path) -> None:
    cfg = tmp_path / "tolerant.toml"
    cfg.write_text(TOLERANT)
    log = tmp_path / "killed.mcap"
    proc = ecp_rt("run", "--config", str(cfg), "--log", str(log))
    try:
        wait_for_samples(log, proc, n=600)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        proc.kill()
    assert proc.returncode == -signal.SIGKILL
    # the log writer is a process of its own: it sees the run's process gone and finishes the
    # file with everything the ring held (an in-process writer left it cut at its last chunk)
    t_end = time.monotonic() + 15.0
    while open_log(log).truncated and time.monotonic() < t_end:
        time.sleep(0.2)
    r = open_log(log)
    assert not r.truncated, r.summary.problem
    seqs = [s.seq for s in r.samples()]
    assert len(seqs) >= 600 and seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert "config" in r.metadata() and "design" in r.metadata() and "run" in r.metadata()
    assert all(e.kind != "shutdown" for e in r.events())  # the run itself never ended
    res = replay(log)  # what the file holds replays exactly
    assert res.samples == len(seqs) and res.max_abs_force_diff_n == 0.0


# ---- bad input -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "code", "message"),
    [
        (
            ["run", "--fast", "--duration", "1", "--config", "/nonexistent/rig.toml"],
            2,
            "file not found",
        ),
        (["run", "--fast"], 2, "--fast needs --duration"),
        (
            ["run", "--fast", "--duration", "1", "--port", "/dev/ttyUSB0"],
            2,
            "the sim backend has no port",
        ),
        (
            ["run", "--backend", "serial", "--fast", "--duration", "1"],
            2,
            "--fast needs --backend sim",
        ),
        (
            ["run", "--backend", "can", "--scenario", "perturbed"],
            2,
            "--scenario is for --backend sim",
        ),
        (
            ["run", "--fast", "--duration", "1", "--log", "/nonexistent/dir/run.mcap"],
            4,
            "cannot open log file",
        ),
        (["replay", "/nonexistent.mcap"], 4, "does not exist"),
        (["plot", "/nonexistent.mcap", "-o", "/tmp"], 4, "does not exist"),
        (["export", "/nonexistent.mcap", "--csv"], 4, "does not exist"),
    ],
)
def test_bad_input_is_a_clear_message(
    args: list[str], code: int, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(args) == code
    _out, err = capsys.readouterr()
    assert message in err and err.startswith("ecp-rt: ") and "Traceback" not in err


def test_corrupt_config_and_not_mcap_logs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[loop\nrate_hz = 1000\n")
    assert main(["run", "--fast", "--duration", "1", "--config", str(bad)]) == 2
    assert "not valid TOML" in capsys.readouterr().err
    bad.write_text("[loop]\nrate_hz = -5.0\n")
    assert main(["run", "--fast", "--duration", "1", "--config", str(bad)]) == 2
    assert "loop.rate_hz" in capsys.readouterr().err
    text = tmp_path / "notes.mcap"
    text.write_text("not a log\n")
    for cmd in (
        ["replay", str(text)],
        ["plot", str(text), "-o", str(tmp_path)],
        ["export", str(text), "--csv"],
    ):
        assert main(cmd) == 4
        assert "is not an MCAP file" in capsys.readouterr().err


@pytest.mark.hardware_like
def test_unwritable_log_never_opens_the_board(tmp_path: Path) -> None:
    """A subprocess, to see the real stderr: one line, exit 4, no traceback."""
    ro = tmp_path / "ro"
    ro.mkdir()
    proc = ecp_rt("run", "--fast", "--duration", "1", "--log", str(ro / "x" / "run.mcap"))
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 4 and "Traceback" not in err and err.count("\n") == 1 and out == ""


def test_an_existing_log_is_kept_unless_overwrite(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "README.md"
    log.write_text("# notes\n")
    code, d, err = run_cli(capsys, "--fast", "--duration", "0.1", "--log", str(log), "--json")
    assert code == 4 == d["exit_code"] and d["stop_kind"] == "log" and d["board_disabled"] is None
    assert "exists" in err and "--overwrite" in err and log.read_text() == "# notes\n"
    args = ("--fast", "--duration", "0.1", "--log", str(log), "--overwrite", "--json")
    code, d, _ = run_cli(capsys, *args)
    assert code == 0 and open_log(log).summary.samples == d["samples"] > 0
    code, _, err = run_cli(capsys, "--fast", "--duration", "0.1", "--no-log", "--overwrite")
    assert code == 2 and "--overwrite" in err


def test_default_logs_are_named_by_start_time_and_backend_and_kept(tmp_path: Path) -> None:
    """Without --log, each run writes a new runs/<UTC start>-<backend>.mcap (runs/ made if
    needed): two runs in the same second keep both logs."""
    for _ in range(2):
        proc = ecp_rt("run", "--fast", "--duration", "0.1", "--json", cwd=tmp_path)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
    logs = sorted((tmp_path / "runs").iterdir())
    assert len(logs) == 2, logs
    for log in logs:
        stamp = datetime.strptime(log.name[:16], "%Y%m%dT%H%M%SZ").replace(tzinfo=UTC)
        assert abs((datetime.now(UTC) - stamp).total_seconds()) < 120
        assert log.name[16:].startswith("-sim") and open_log(log).summary.samples > 0
    assert json.loads(out)["log_path"] in {str(Path("runs") / log.name) for log in logs}


def test_default_log_path_takes_the_next_free_name(tmp_path: Path) -> None:
    when = datetime(2026, 12, 15, 1, 45, 2, tzinfo=UTC)
    first = default_log_path("can", tmp_path, when)
    assert first == tmp_path / "20261215T014502Z-can.mcap"
    first.touch()
    second = default_log_path("can", tmp_path, when)
    assert second == tmp_path / "20261215T014502Z-can-2.mcap"
    second.touch()
    assert default_log_path("can", tmp_path, when).name == "20261215T014502Z-can-3.mcap"


def test_log_cut_short_is_read_up_to_the_cut(
    fast_log: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, _ = fast_log
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    assert main(["replay", str(cut), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["truncated"] and d["samples"] > 0 and d["max_abs_force_diff_n"] == 0.0
    assert main(["export", str(cut), "--csv", "-o", str(tmp_path / "cut.csv")]) == 0
    assert "(the log was cut short: unreadable after byte" in capsys.readouterr().err
    for size in (20, 100):  # the magic and part of the header; the header and a schema
        cut.write_bytes(data[:size])
        for cmd in (["replay"], ["plot", "-o", str(tmp_path / "fig")]):
            assert main([cmd[0], str(cut), *cmd[1:]]) == 4
            err = capsys.readouterr().err
            assert f"was cut short (unreadable after byte {size}" in err, err
            assert "not written by" not in err and "holds 0 samples" in err
        assert main(["export", str(cut), "--csv", "-o", "-"]) == 0
        assert "exported 0 rows (the log was cut short" in capsys.readouterr().err
    not_ours = tmp_path / "other.mcap"  # complete, but not a run log
    with McapLogger(not_ours):
        pass
    assert main(["replay", str(not_ours)]) == 4
    assert "it was not written by `ecp-rt run`" in capsys.readouterr().err


# ---- plot and export -----------------------------------------------------------------------------


@pytest.mark.slow
def test_plot_and_export(
    fast_log: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, _ = fast_log
    assert main(["plot", str(path), "-o", str(tmp_path / "fig")]) == 0
    files = capsys.readouterr().out.split()
    assert len(files) == 3 and all(Path(f).stat().st_size > 1000 for f in files)
    assert main(["export", str(path), "--csv", "-o", str(tmp_path / "run.csv")]) == 0
    lines = (tmp_path / "run.csv").read_text().splitlines()
    assert len(lines) == open_log(path).summary.samples + 1 and lines[0].startswith("t_host [s]")
    assert main(["export", str(path), "--csv"]) == 0 and path.with_suffix(".csv").exists()
    capsys.readouterr()
    # unwritable outputs: exit 4, one line
    assert main(["plot", str(path), "-o", str(tmp_path / "run.csv")]) == 4  # a file, not a dir
    assert main(["export", str(path), "--csv", "-o", str(tmp_path)]) == 4  # a dir, not a file
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and all(line.startswith("ecp-rt: cannot ") for line in err), err


def test_a_logs_figures_show_the_errors_from_the_reference_it_followed(tmp_path) -> None:
    """`ecp-rt plot` of a reference run: x4 is cart 2's distance from its reference at each tick
    (the sample's set point), not from the configured set point; idle ticks fall back to it."""
    import numpy as np

    from ecp_rt.cli.log_figures import log_signals

    log = tmp_path / "ref.mcap"
    args = ["run", "--fast", "--duration", "4", "--log", str(log), "--json"]
    assert main([*args, "--reference", "step:size_m=0.01,dwell_s=1.5"]) == 0
    reader = open_log(log)
    samples = list(reader.samples())
    rows = np.array(
        [(s.t_board_s, *s.q_m, s.xi[1], s.xi[4], s.tau_n, *s.r_m) for s in samples], dtype=float
    )
    cfg = load_config()
    sig = log_signals("hinf", rows, cfg.qdi, cfg.qdo)
    control = np.isfinite(rows[:, 7])
    assert np.array_equal(sig.x4[control], rows[control, 2] - rows[control, 7])
    assert np.array_equal(sig.x4[~control], rows[~control, 2] - cfg.qdo)
    assert np.ptp(rows[control, 7]) > 0.009  # the reference moved cart 2's set point by 10 mm


@pytest.mark.slow
@pytest.mark.hardware_like
def test_a_realtime_sim_run_beside_a_cpu_hog_ends_by_its_duration(tmp_path: Path) -> None:
    """A --realtime run of 10 s with a busy process on a core ends by its duration: nothing on the
    loop thread builds a plant mode or wakes a BLAS pool (5 of 6 such runs stopped on overruns
    before). Where SCHED_FIFO is refused the run is normal-scheduled and says so."""
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        proc = ecp_rt("run", "--realtime", "--duration", "10", "--log", str(tmp_path / "rt.mcap"),
                      "--json")  # fmt: skip
        out, err = proc.communicate(timeout=120)
    finally:
        hog.kill()
        hog.wait()
    d = json.loads(out)
    assert proc.returncode == 0 and d["stop_kind"] == "duration", (d["stop_reason"], err)
    assert d["log_dropped"] == 0 and d["samples"] >= 10_000
    assert any(a.startswith("BLAS single-threaded") for a in d["realtime"]["applied"])


@pytest.mark.hardware_like
def test_sigkill_of_the_log_writer_stops_the_run_safely(tmp_path: Path) -> None:
    """The writer process killed mid-run: a `log` stop (exit 4) with zero force and the board
    disabled, and the file readable with what it had written."""
    cfg = tmp_path / "tolerant.toml"
    cfg.write_text(TOLERANT)
    log = tmp_path / "writer-killed.mcap"
    proc = ecp_rt("run", "--config", str(cfg), "--log", str(log), "--json")
    try:
        wait_for_samples(log, proc, n=600)
        children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
        writers = [int(c) for c in children if "spawn" in Path(f"/proc/{c}/cmdline").read_text()]
        assert len(writers) == 1, children
        os.kill(writers[0], signal.SIGKILL)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    d = json.loads(out)
    assert proc.returncode == 4 and d["stop_kind"] == "log", (d["stop_reason"], err)
    assert d["board_disabled"] is True and "log writer" in d["stop_reason"]
    r = open_log(log)
    seqs = [s.seq for s in r.samples()]
    assert len(seqs) >= 600 and seqs == list(range(seqs[0], seqs[0] + len(seqs)))
