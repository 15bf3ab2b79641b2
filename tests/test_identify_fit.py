"""`ecp-rt identify fit` on logs of a rig whose parameters the fit is not told (a sim plant file,
encoder noise on), zeroed as docs/commissioning.md says (cart 1 about the middle of its gap, so
a+b is negative): the estimates, the overlay, every way a set of logs can be unfit, and the fits
that must not be used."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from ecp_rt.cli.main import main
from ecp_rt.config import load_config
from ecp_rt.sweep.spec import load_sweep

HIDDEN = {
    "m1": 1.12,
    "m2": 1.21,
    "sigma01": 1.6,
    "sigma02": 1.9,
    "fc1": 0.22,
    "fc2": 0.27,
    "k": 470.0,
    "c": 0.0072,
    "ab": -0.0032,  # zeroed with cart 1 0.4 mm from the middle of its gap: a+b = -c/2 + 0.4 mm
    "force_scale": 0.88,
}
EXPERIMENTS = ("breakaway", "velocity", "chirp", "gap", "bump")


def hidden_rig(path: Path, **changes: float) -> Path:
    plant = {**HIDDEN, **changes}
    body = "\n".join(f"{k} = {v!r}" for k, v in plant.items())
    path.write_text(f"[plant]\n{body}\n[simulation]\nnoise_std_m = 2e-6\nnoise_seed = 7\n")
    return path


def record(tmp: Path, name: str, rig: Path, *extra: str, log: str | None = None) -> Path:
    out = tmp / (log or f"{name}.mcap")
    args = ["identify", "run", name, "--fast", "--json", "--log", str(out), "--sim-plant", str(rig)]
    assert main([*args, *extra]) in (0, 6)
    return out


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("identify")
    rig = hidden_rig(tmp / "hidden.toml")
    out = {name: record(tmp, name, rig) for name in EXPERIMENTS}
    out["chirp-mass"] = record(tmp, "chirp", rig, "--added-mass-kg", "0.5", log="chirp-mass.mcap")
    out["held"] = record(tmp, "bump", rig, log="held.mcap")
    return out


def record_on(tmp: Path, name: str, config: str) -> Path:
    """``name`` recorded on the hidden rig with a model configuration of ``config`` (TOML)."""
    model = tmp / "model.toml"
    model.write_text(config)
    return record(tmp, name, hidden_rig(tmp / "hidden.toml"), "--config", str(model))


def fit(capsys, *args: str) -> tuple[int, str, str]:
    code = main(["identify", "fit", *args])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.slow
def test_the_fit_finds_a_rig_it_is_not_told(logs, tmp_path, capsys):
    """The issue's targets on one hidden rig: masses, k and the force scale within 3 %, viscous
    and Coulomb friction within 10 % (or 0.02 N), c and a+b within 0.2 mm; intervals for all;
    the overlay is a working --config; the held-out log is predicted about as well as the fitted
    ones. (How often the intervals cover the truth is a figure over many rigs:
    bench/bench_identify.py.)"""
    out = tmp_path / "rig.toml"
    fitted = [str(logs[n]) for n in (*EXPERIMENTS, "chirp-mass")]
    held = ["--hold-out", str(logs["held"])]
    sweep = tmp_path / "check.toml"
    code, text, err = fit(capsys, *fitted, *held, "-o", str(out), "--sweep", str(sweep), "--json")
    assert code == 0, err
    d = json.loads(text)
    values, ci = d["values"], d["ci95"]
    for p in ("m1", "m2", "k", "force_scale"):
        assert abs(values[p] / HIDDEN[p] - 1) < 0.03, (p, values[p])
    for p in ("sigma01", "sigma02"):
        assert abs(values[p] / HIDDEN[p] - 1) < 0.10, (p, values[p])
    for p in ("fc1", "fc2"):
        assert abs(values[p] - HIDDEN[p]) < max(0.1 * HIDDEN[p], 0.02), (p, values[p])
    for p in ("c", "ab"):
        assert abs(values[p] - HIDDEN[p]) < 2e-4, (p, values[p])
    assert all(0.0 < ci[p] < abs(HIDDEN[p]) for p in HIDDEN), ci
    assert d["usable"] and d["problems"] == [] and d["converged"]
    assert d["interval_warnings"] == []
    # a rig of the model's own family: explained to the noise floor, fitted and held out alike
    diagnosis = d["diagnosis"]
    assert not diagnosis["mismatched"] and diagnosis["advice"] == [], diagnosis["verdict"]
    assert {x["log"] for x in diagnosis["logs"]} == {*fitted, str(logs["held"])}
    assert "warning" not in err
    held = d["held_out_rms_counts"][str(logs["held"])]
    assert held < 3.0 * max(d["residual_rms_counts"].values())
    overlay = tomllib.loads(out.read_text())
    assert set(overlay) == {"plant"} and overlay["plant"]["k"] == pytest.approx(values["k"], 1e-5)
    assert load_config(out).plant.force_scale == pytest.approx(values["force_scale"], 1e-5)
    for log in fitted:
        assert log in out.read_text()  # provenance: every log named with its digest
    # the sweep over the intervals: the overlay's controller on rigs drawn within them
    check = load_sweep(sweep)
    assert check.nominal.plant.k == pytest.approx(values["k"], 1e-5)
    for draw in check.vary:
        name = str(draw.key).removeprefix("plant.")
        lo, hi = draw.numbers
        assert lo <= HIDDEN[name] + ci[name] and hi >= HIDDEN[name] - ci[name]
        assert hi - lo == pytest.approx(2 * ci[name], rel=1e-4, abs=1e-9)


def test_without_the_added_mass_the_fit_says_what_to_add(logs, capsys):
    code, _, err = fit(capsys, *(str(logs[n]) for n in EXPERIMENTS))
    assert code == 2 and "cannot be separated" in err and "--added-mass-kg" in err


def test_without_contact_experiments_the_fit_names_what_is_missing(logs, capsys):
    code, _, err = fit(capsys, str(logs["breakaway"]), str(logs["chirp"]), str(logs["chirp-mass"]))
    assert code == 2 and "do not determine" in err
    assert "identify run gap" in err and "identify run bump" in err


def test_a_log_given_twice_is_refused(logs, capsys):
    code, _, err = fit(capsys, str(logs["chirp"]), str(logs["chirp"]))
    assert code == 2 and "is the same log as" in err


def test_a_controller_run_is_not_an_experiment(tmp_path, capsys):
    run_log = tmp_path / "run.mcap"
    assert main(["run", "--fast", "--duration", "0.5", "--log", str(run_log), "--json"]) == 0
    capsys.readouterr()
    code, _, err = fit(capsys, str(run_log))
    assert code == 2 and "not an identification experiment" in err and str(run_log) in err


def test_logs_of_different_rigs_are_refused(logs, tmp_path, capsys):
    log = record_on(tmp_path, "gap", "[encoder]\ncounts_per_m = 200000.0\n")
    code, _, err = fit(capsys, str(logs["chirp"]), str(log))
    assert code == 2 and "encoder.counts_per_m" in err and "different" in err


def test_an_unfinished_experiment_is_refused(tmp_path, capsys):
    log = record_on(tmp_path, "velocity", "[setpoint]\nqdo = 0.065\n")  # cart 2 meets the limit
    code, _, err = fit(capsys, str(log))
    assert code == 2 and "did not finish" in err


def test_a_log_cut_short_is_refused(logs, tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    data = logs["gap"].read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    code, _, err = fit(capsys, str(cut))
    assert code == 2 and "cut short" in err


def test_carts_that_never_moved_are_refused(tmp_path, capsys):
    stuck = hidden_rig(tmp_path / "stuck.toml", fc1=3.0)  # more than the ramps' 2 N
    log = record(tmp_path, "breakaway", stuck)
    code, _, err = fit(capsys, str(log))
    assert code == 2 and "never moved" in err


def test_a_saturated_force_is_refused(tmp_path, capsys):
    log = record_on(tmp_path, "chirp", "[actuator]\nforce_limit_n = 1.0\n")
    code, _, err = fit(capsys, str(log))
    assert code == 2 and "actuator's limit" in err


def test_an_existing_output_is_kept_unless_overwrite(logs, tmp_path, capsys):
    out = tmp_path / "rig.toml"
    out.write_text("keep me\n")
    code, _, err = fit(capsys, str(logs["chirp"]), "-o", str(out))
    assert code == 4 and "--overwrite" in err and out.read_text() == "keep me\n"


def test_a_fit_that_does_not_converge_is_refused_without_an_overlay(logs, tmp_path, capsys):
    out = tmp_path / "rig.toml"
    fitted = [str(logs[n]) for n in (*EXPERIMENTS, "chirp-mass")]
    code, text, err = fit(capsys, *fitted, "-o", str(out), "--json", "--max-evaluations", "1")
    assert code == 7, err
    d = json.loads(text)
    assert not d["usable"] and not d["converged"] and d["output"] is None
    assert any("before converging" in p for p in d["problems"])
    assert "before converging" in err and "no overlay written" in err
    assert not out.exists()


def test_an_unwritable_output_is_refused_before_the_fit(logs, tmp_path, capsys):
    out = tmp_path / "missing" / "rig.toml"
    code, _, err = fit(capsys, str(logs["chirp"]), str(logs["chirp-mass"]), "-o", str(out))
    assert code == 4 and "cannot write the overlay" in err and str(out) in err


# Physics the fit's model leaves out, within the ranges of a lab rig (docs/simulation.md)
UNMODELLED = {
    "fs_ratio1": 1.35,
    "fs_ratio2": 1.3,
    "stribeck_v1": 0.004,
    "stribeck_v2": 0.006,
    "fc_asym1": 0.08,
    "fc_asym2": -0.06,
    "amp_lag_s": 0.001,
    "ripple": 0.015,
}


@pytest.fixture(scope="module")
def unmodelled_logs(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    """The plan's logs of a rig with the physics of UNMODELLED (the chirp again with 2 kg)."""
    tmp = tmp_path_factory.mktemp("unmodelled")
    rig = hidden_rig(tmp / "unmodelled.toml", **UNMODELLED)
    fitted = [str(record(tmp, name, rig)) for name in EXPERIMENTS]
    fitted.append(str(record(tmp, "chirp", rig, "--added-mass-kg", "2", log="chirp2.mcap")))
    return fitted


@pytest.mark.slow
def test_a_rig_with_physics_the_model_leaves_out_is_flagged(unmodelled_logs, capsys):
    """Stribeck friction, direction-dependent Coulomb levels, an amplifier lag and force ripple:
    the plain model's fit is still usable (exit 0), but the verdict says it does not explain the
    logs, names the experiments it misses and says what to do, on stderr and in the JSON."""
    capsys.readouterr()
    code, text, err = fit(capsys, *unmodelled_logs, "--json", "--extensions", "none")
    assert code == 0, err
    diagnosis = json.loads(text)["diagnosis"]
    assert diagnosis["mismatched"] and "does not explain" in diagnosis["verdict"]
    missed = [x for x in diagnosis["logs"] if not x["explained"]]
    assert len(missed) >= 3 and all(x["ratio"] > 3.0 for x in missed)
    assert all(x["lag1_autocorrelation"] > 0.5 for x in missed)  # structured, not noise
    assert diagnosis["advice"] and "warning: the model does not explain" in err


@pytest.mark.slow
def test_the_fit_extends_its_model_for_the_physics_it_left_out(unmodelled_logs, tmp_path, capsys):
    """The same logs with the extensions chosen by evidence (the default): the amplifier's lag
    and a static friction level are chosen and predict the pieces better, the lag's estimate is
    near the rig's, every truth lies inside its 95 % interval (the model term included while
    the verdict still says the model misses: the ripple and the Stribeck velocity are not
    fitted), and the overlay is a working --config with the extensions' keys."""
    out = tmp_path / "rig.toml"
    code, text, err = fit(capsys, *unmodelled_logs, "--json", "-o", str(out))
    assert code == 0, err
    d = json.loads(text)
    truth = {**HIDDEN, **UNMODELLED}
    assert {"lag", "static"} <= set(d["extensions"]), d["candidates"]
    chosen = [c for c in d["candidates"] if c["chosen"]]
    assert len(chosen) == 1 and tuple(chosen[0]["extensions"]) == tuple(d["extensions"])
    plain = next(c for c in d["candidates"] if not c["extensions"])
    assert chosen[0]["prediction_error"] < 0.95 * plain["prediction_error"]
    values, ci = d["values"], d["ci95"]
    for p in HIDDEN:
        assert abs(values[p] - truth[p]) <= ci[p], (p, values[p], ci[p])
    assert abs(values["m1"] / truth["m1"] - 1) < 0.03, values["m1"]
    assert abs(values["amp_lag_s"] / truth["amp_lag_s"] - 1) < 0.5, values["amp_lag_s"]
    for p in ("fs_ratio1", "fs_ratio2"):
        assert 1.0 < values[p] < 2.0, (p, values[p])
    if d["diagnosis"]["mismatched"]:
        assert set(d["model_term"]) == set(HIDDEN)
        assert all(ci[p] >= d["model_term"][p] for p in HIDDEN)
    overlay = load_config(out).plant
    assert overlay.amp_lag_s == pytest.approx(values["amp_lag_s"], rel=1e-5)
    assert overlay.fs_ratio1 == pytest.approx(values["fs_ratio1"], rel=1e-5)
    header = out.read_text()
    assert "# Model: the plain model with " in header and "chosen by its leave-one-piece" in header
