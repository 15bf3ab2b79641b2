"""`ecp-rt sweep`: the sweep spec, strict metrics, the run rows, parallel execution (joblib
processes and a real Dask cluster give the same rows), the table and summary, bad input."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from ecp_rt.cli.exit_codes import exit_code_of
from ecp_rt.cli.main import main
from ecp_rt.sweep.engine import SchedulerError, execute
from ecp_rt.sweep.metrics import run_metrics
from ecp_rt.sweep.runner import run_one
from ecp_rt.sweep.spec import SweepError, load_sweep, parse_flag
from ecp_rt.sweep.table import summary, write_parquet

SMALL = """\
[sweep]
rigs = 2
seed = 7
duration_s = 2.0
controllers = ["hinf", "pi-paper"]
scenarios = ["unperturbed", "perturbed"]
[vary]
"plant.fc1" = {scale = [0.5, 1.5]}
"initial.x0[3]" = {uniform = [-0.03, -0.01]}
[grid]
"plant.c" = {scale = [0.5, 2.0]}
"""


def write(tmp_path: Path, text: str, name: str = "sweep.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def rows_without_timing(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


# ---- metrics ------------------------------------------------------------------------------------


def test_metrics_of_a_damped_oscillation() -> None:
    t = np.arange(0.0, 20.0, 1e-3)
    x4 = -0.02 * np.exp(-t) * np.cos(3.0 * t)
    m = run_metrics(t, x4, np.sin(t), band_m=5e-4)
    last_out = t[np.flatnonzero(np.abs(x4) > 5e-4)[-1]]
    assert m.settling_time_s == pytest.approx(last_out + 1e-3)
    assert m.band_margin_m == pytest.approx(5e-4 - float(np.max(np.abs(x4[t > 15.0]))))
    # the first overshoot past the set point, opposite the initial error
    t_peak = t[np.argmax(x4)]
    assert m.overshoot_m == pytest.approx(float(np.max(x4))) and 0.5 < t_peak < 1.5
    assert m.peak_force_n == pytest.approx(1.0, abs=1e-6) and not m.stalled
    assert m.residual_p2p_m < 1e-6 and m.iae_m_s == pytest.approx(np.sum(np.abs(x4)) * 1e-3)


def test_metrics_of_a_run_stuck_outside_the_band() -> None:
    t = np.arange(0.0, 20.0, 1e-3)
    x4 = np.where(t < 1.0, -0.02 + 0.019 * t, -0.001)  # crawls, then sticks 1 mm short
    m = run_metrics(t, x4, np.zeros_like(t))
    assert m.settling_time_s is None and m.rms_after_settling_m is None
    assert m.band_margin_m == pytest.approx(5e-4 - 1e-3) and m.stalled
    assert m.overshoot_m == 0.0 and m.final_error_m == pytest.approx(1e-3)


def test_leaving_the_band_again_resets_the_settling_time() -> None:
    t = np.arange(0.0, 10.0, 1e-2)
    x4 = np.full_like(t, 1e-4)
    x4[(t > 6.0) & (t < 6.5)] = 6e-4  # a late excursion, 0.1 mm outside
    m = run_metrics(t, x4, np.zeros_like(t))
    assert m.settling_time_s == pytest.approx(6.5, abs=0.011)
    assert m.band_margin_m == pytest.approx(-1e-4)  # the excursion lies within the last 5 s


# ---- the spec -----------------------------------------------------------------------------------


def test_the_spec_expands_to_every_rig_controller_and_scenario(tmp_path: Path) -> None:
    sweep = load_sweep(write(tmp_path, SMALL))
    runs = sweep.runs()
    assert len(runs) == 2 * 2 * 2 * 2  # (2 Monte Carlo rigs x 2 grid values) x 2 x 2
    assert [r.run_id for r in runs] == list(range(len(runs)))
    rigs = {r.rig_id: dict(r.rig) for r in runs}
    assert len(rigs) == 4 and {round(v["plant.c"], 6) for v in rigs.values()} == {0.005, 0.02}
    assert all(
        0.15 <= v["plant.fc1"] <= 0.45 and -0.03 <= v["initial.x0[3]"] <= -0.01
        for v in rigs.values()
    )
    # each rig keeps its draw and its noise seed across controllers and scenarios
    by_rig = {}
    for r in runs:
        by_rig.setdefault(r.rig_id, set()).add((r.rig, r.noise_seed))
    assert all(len(v) == 1 for v in by_rig.values())
    again = load_sweep(write(tmp_path, SMALL)).runs()
    assert [(r.rig, r.noise_seed) for r in again] == [(r.rig, r.noise_seed) for r in runs]
    other = load_sweep(write(tmp_path, SMALL.replace("seed = 7", "seed = 8"))).runs()
    assert [r.rig for r in other] != [r.rig for r in runs]


def test_flags_override_and_extend_the_file(tmp_path: Path) -> None:
    sweep = load_sweep(
        write(tmp_path, SMALL),
        rigs=3,
        controllers=["hinf"],
        vary=[parse_flag("plant.m2=scale:0.8:1.2", grid=False)],
        grid=[parse_flag("plant.k=scale:0.7,1,1.3", grid=True)],
    )
    assert sweep.rigs == 3 and sweep.controllers == ("hinf",)
    assert sweep.varied_keys() == ["plant.fc1", "initial.x0[3]", "plant.m2", "plant.c", "plant.k"]
    assert len(sweep.runs()) == 3 * 2 * 3 * 1 * 2


def test_rig_keys_change_the_rig_only_other_keys_both() -> None:
    from ecp_rt.config import load_config
    from ecp_rt.sweep.spec import controller_config, rig_config

    nominal = load_config().data
    rig = (("plant.fc1", 0.9), ("design.rho", 50.0), ("initial.x0[3]", -0.01))
    plant, ctl = rig_config(nominal, rig), controller_config(nominal, rig)
    assert plant.plant.fc1 == 0.9 and ctl.plant.fc1 == nominal["plant"]["fc1"]
    assert plant.design.rho == ctl.design.rho == 50.0
    assert plant.initial.x0[3] == -0.01 and ctl.initial.x0 == tuple(nominal["initial"]["x0"])


def test_design_from_the_rig_tells_the_controllers_what_a_fit_estimates_and_nothing_else() -> None:
    """A perfect commissioning: the rig's masses, frictions, gap and the fit's extensions reach
    the controllers; what no fit estimates (the encoder noise, the ripple, the start) does not."""
    from ecp_rt.config import load_config
    from ecp_rt.sweep.spec import controller_config, load_sweep

    nominal = load_config().data
    rig = (
        ("plant.fc1", 0.9),
        ("plant.m2", 1.4),
        ("plant.fs_ratio1", 1.3),
        ("plant.stribeck_v1", 0.004),
        ("plant.ripple", 0.01),
        ("simulation.noise_std_m", 2e-6),
        ("initial.x0[3]", -0.01),
    )
    ctl = controller_config(nominal, rig, "rig")
    assert (ctl.plant.fc1, ctl.plant.m2, ctl.plant.fs_ratio1) == (0.9, 1.4, 1.3)
    assert ctl.plant.stribeck_v1 == 0.004
    assert ctl.plant.ripple == nominal["plant"]["ripple"]
    assert ctl.simulation.noise_std_m == nominal["simulation"]["noise_std_m"]
    assert ctl.initial.x0 == tuple(nominal["initial"]["x0"])
    assert controller_config(nominal, rig).plant.fc1 == nominal["plant"]["fc1"]
    sweep = load_sweep(None, design_from="rig", vary=[])
    assert {r.design_from for r in sweep.runs()} == {"rig"}


def test_design_from_the_rig_tells_exactly_what_the_fit_estimates() -> None:
    from ecp_rt.ident.fit import EXTENSIONS, model_params
    from ecp_rt.sweep.spec import IDENTIFIED_KEYS

    assert {f"plant.{p}" for p in model_params(tuple(EXTENSIONS))} == IDENTIFIED_KEYS


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ('[vary]\n"plant.mass" = {scale = [0.5, 1.5]}\n', "plant.mass is not a configuration key"),
        ('[vary]\n"plant.fc1" = {scale = [1.0, 1.0]}\n', "plant.fc1 is an empty range"),
        ('[grid]\n"plant.k" = {values = []}\n', "plant.k is an empty grid"),
        ('[vary]\n"plant.m1" = {uniform = [-1.0, 1.0]}\n', "plant.m1 reaches -1"),
        ('[vary]\n"plant.fc1" = {normal = [0.3, 0.1]}\n', "plant.fc1 must be"),
        ('[vary]\n"initial.x0" = {scale = [0.5, 1.5]}\n', "vary an element, e.g. initial.x0[0]"),
        ("[sweep]\nrigs = 0\n", "sweep.rigs"),
        ("[sweep]\ndesign_from = 'truth'\n", "sweep.design_from must be one of nominal, rig"),
        ("[sweep]\ncontrollers = ['lqr']\n", "unknown controller 'lqr'"),
        ("[sweep]\nrunz = 3\n", "sweep.runz unknown key"),
        ("[sweeps]\nrigs = 3\n", "unknown section [sweeps]"),
        ("[sweep\n", "not valid TOML"),
    ],
)
def test_bad_sweeps_name_the_key(tmp_path: Path, text: str, needle: str) -> None:
    with pytest.raises(SweepError) as e:
        load_sweep(write(tmp_path, text))
    assert needle in str(e.value) and exit_code_of(e.value) == 2


def test_bad_input_on_the_command_line_is_one_line_exit_2(tmp_path: Path) -> None:
    bad = write(tmp_path, '[vary]\n"plant.m1" = {uniform = [-1.0, 1.0]}\n')
    for argv in ([str(bad)], ["--vary", "plant.fc1=scale:1.5"], ["/nonexistent/sweep.toml"]):
        r = subprocess.run(
            [sys.executable, "-m", "ecp_rt.cli.main", "sweep", *argv],
            capture_output=True,
            text=True,
        )
        assert (
            r.returncode == 2
            and r.stderr.startswith("ecp-rt: sweep error")
            and "Traceback" not in r.stderr
        ), r.stderr
        assert r.stderr.count("\n") == 1


def test_an_unwritable_table_is_refused_before_the_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import ecp_rt.sweep.engine

    def no_runs(*args: object, **kwargs: object) -> None:
        raise AssertionError("the runs started before the output was checked")

    monkeypatch.setattr(ecp_rt.sweep.engine, "execute", no_runs)
    for target in (tmp_path / "missing" / "runs.parquet", tmp_path):
        assert main(["sweep", "--rigs", "1", "-o", str(target)]) == 4
        err = capsys.readouterr().err
        assert err.startswith(f"ecp-rt: cannot write the table of runs {target}: "), err
        assert err.count("\n") == 1


# ---- runs ---------------------------------------------------------------------------------------


def test_a_run_is_reproducible_and_a_failed_run_is_a_row(tmp_path: Path) -> None:
    # each range alone is valid; together they put cart 2's start beyond travel_max for some rigs
    text = (
        "[sweep]\nrigs = 6\nseed = 1\nduration_s = 2.0\n[vary]\n"
        '"setpoint.qdo" = {uniform = [0.05, 0.09]}\n"initial.x0[3]" = {uniform = [0.0, 0.04]}\n'
    )
    sweep = load_sweep(write(tmp_path, text))
    result = execute(sweep.runs(), jobs=1)
    bad = [r for r in result.rows if r["error"] is not None]
    good = [r for r in result.rows if r["error"] is None]
    assert bad and good and result.failed == len(bad) and result.complete
    assert all("ConfigError" in r["error"] and "initial.x0" in r["error"] for r in bad)
    assert all(r["settling_time_s"] is None and r["peak_force_n"] is None for r in bad)
    for row in good:
        qdo, x4 = row["setpoint.qdo"], row["initial.x0[3]"]
        assert qdo + x4 <= 0.1 and row["peak_force_n"] > 0
    spec = sweep.runs()[next(i for i, r in enumerate(result.rows) if r["error"] is None)]
    assert rows_without_timing([run_one(spec)]) == rows_without_timing([result.rows[spec.run_id]])


def test_a_nominal_run_matches_the_closed_loop_simulation(tmp_path: Path) -> None:
    from ecp_rt.config import load_config
    from ecp_rt.control.registry import make_controller
    from ecp_rt.plant.scenarios import SCENARIOS
    from ecp_rt.studies.scenarios import run_closed_loop

    sweep = load_sweep(None, duration_s=3.0, scenarios=["perturbed"])
    (row,) = execute(sweep.runs(), jobs=1).rows
    cfg = load_config()
    trace = run_closed_loop(cfg, make_controller("hinf", cfg), SCENARIOS["perturbed"], 3.0)
    m = run_metrics(trace.t, trace.x[:, 2], trace.tau)
    assert row["final_error_m"] == m.final_error_m and row["peak_force_n"] == m.peak_force_n
    assert row["iae_m_s"] == m.iae_m_s


def test_ctrl_c_keeps_the_finished_rows(tmp_path: Path) -> None:
    sweep = load_sweep(write(tmp_path, SMALL))
    seen: list[dict] = []

    def interrupt_after_three(row: dict) -> None:
        seen.append(row)
        if len(seen) == 3:
            raise KeyboardInterrupt

    result = execute(sweep.runs(), jobs=1, on_row=interrupt_after_three)
    assert result.interrupted and not result.complete and len(result.rows) == 3
    s = summary(sweep, result)["sweep"]
    assert s["finished_runs"] == 3 and s["planned_runs"] == 16 and s["complete"] is False
    table = pq.read_table(write_parquet(sweep, result, tmp_path / "partial.parquet"))
    assert table.num_rows == 3


@pytest.mark.slow
def test_local_processes_and_a_dask_cluster_give_the_same_rows(
    tmp_path: Path,
) -> None:
    from distributed import LocalCluster

    sweep = load_sweep(write(tmp_path, SMALL), controllers=["hinf"], rigs=1)
    runs = sweep.runs()
    here = execute(runs, jobs=1)
    pool = execute(runs, jobs=2)
    assert pool.where == "local, 2 processes"
    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        dask = execute(runs, scheduler=cluster.scheduler_address)
    assert dask.where.startswith(f"dask {cluster.scheduler_address} (2 workers")
    reference = rows_without_timing(here.rows)
    assert rows_without_timing(pool.rows) == reference
    assert rows_without_timing(dask.rows) == reference
    assert all(r["error"] is None for r in here.rows)


def test_an_unreachable_scheduler_is_exit_5() -> None:
    sweep = load_sweep(None, duration_s=2.0)
    with pytest.raises(SchedulerError, match=re.escape("tcp://127.0.0.1:9")) as e:
        execute(sweep.runs(), scheduler="tcp://127.0.0.1:9")
    assert exit_code_of(e.value) == 5


# ---- the command --------------------------------------------------------------------------------


@pytest.mark.slow
def test_the_command_writes_the_table_summary_and_figures(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sweep_file = write(tmp_path, SMALL)
    out = tmp_path / "runs.parquet"
    code = main(
        [
            "sweep",
            str(sweep_file),
            "-o",
            str(out),
            "--plot",
            str(tmp_path / "fig"),
            "--json",
            "--jobs",
            "2",
        ]
    )
    assert code == 0
    s = json.loads(capsys.readouterr().out)
    assert (
        s["sweep"]["finished_runs"] == s["sweep"]["planned_runs"] == 16 and s["sweep"]["complete"]
    )
    assert set(s["controllers"]) == {"hinf", "pi-paper"}
    hinf = s["controllers"]["hinf"]["all"]
    assert hinf["runs"] == 8 and set(hinf["metrics"]) >= {"settling_time_s", "overshoot_m"}
    assert set(s["controllers"]["hinf"]["scenarios"]) == {"unperturbed", "perturbed"}
    table = pq.read_table(out)
    assert table.num_rows == 16
    assert {"plant.fc1 [N]", "initial.x0[3] [m]", "plant.c [m]", "settling_time [s]"} <= set(
        table.column_names
    )
    assert table.column("run_id").to_pylist() == list(range(16))
    figs = [Path(f) for f in s["sweep"]["figures"]]
    assert figs and all(f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for f in figs)
    # the human summary: one row per controller
    assert main(["sweep", str(sweep_file), "--jobs", "1", "--rigs", "1"]) == 0
    text = capsys.readouterr().out
    assert "of 8 runs" in text and any(line.startswith("hinf ") for line in text.splitlines())
    assert not math.isnan(hinf["metrics"]["peak_force_n"]["max"])


def test_start_keys_put_carts_at_rest_in_the_gap() -> None:
    from ecp_rt.config import load_config
    from ecp_rt.sweep.spec import ParamKey, rig_config

    nominal = load_config()
    rig = rig_config(nominal.data, (("plant.c", 0.02), ("start.x4", 0.01), ("start.gap", 1.0)))
    x1, v1, _, x4, v2 = rig.initial.x0
    assert (x4, v1, v2) == (0.01, 0.0, 0.0) and x1 - x4 == pytest.approx(0.01)  # on the contact
    assert ParamKey.parse("start.gap").nominal(nominal) == pytest.approx(-2.0)  # the paper's start
    assert ParamKey.parse("start.x4").unit == "m"
    with pytest.raises(SweepError, match=r"start\.x5 is not a start key"):
        ParamKey.parse("start.x5")


def test_the_packaged_population_sweep_is_valid() -> None:
    from importlib import resources

    path = resources.files("ecp_rt.data").joinpath("sweeps/population.toml")
    sweep = load_sweep(str(path))
    assert sweep.rigs >= 1000 and set(sweep.controllers) == {
        "hinf",
        "hinf-nominal",
        "pid",
        "pi-paper",
    }
    assert {"plant.fc1", "plant.c", "start.x4", "start.gap"} <= set(sweep.varied_keys())


def test_the_packaged_effects_sweep_draws_what_the_plain_model_leaves_out() -> None:
    """effects.toml: the population's keys plus every extension's parameters, the ripple and the
    force scale; its controllers are told what a fit would find (design_from = "rig")."""
    from importlib import resources

    from ecp_rt.ident.fit import EXTENSIONS

    base = load_sweep(str(resources.files("ecp_rt.data").joinpath("sweeps/population.toml")))
    sweep = load_sweep(str(resources.files("ecp_rt.data").joinpath("sweeps/effects.toml")))
    extension_keys = {f"plant.{p}" for e in EXTENSIONS.values() for p in e.params}
    extension_keys |= {"plant.stribeck_v2", "plant.ripple", "plant.force_scale"}
    assert set(base.varied_keys()) | extension_keys <= set(sweep.varied_keys())
    assert sweep.design_from == "rig" and sweep.rigs >= 1000
