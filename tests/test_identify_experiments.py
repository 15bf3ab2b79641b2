"""The identification experiments on the sim backend: they run to their end and log what the fit
needs, keep to their force and travel, and the plan adds up."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ecp_rt.cli.main import main
from ecp_rt.config import load_config
from ecp_rt.ident.experiments import EXPERIMENTS
from ecp_rt.ident.moves import MoveContext, Track
from ecp_rt.log.reader import open_log

RIG_TIME_S = 180.0  # the budget for all experiments together


def run(tmp_path: Path, capsys, name: str, *extra: str) -> tuple[int, dict, Path]:
    log = tmp_path / f"{name}.mcap"
    code = main(["identify", "run", name, "--fast", "--json", "--log", str(log), *extra])
    out = capsys.readouterr().out
    return code, json.loads(out), log


def signals(log: Path) -> tuple[np.ndarray, np.ndarray]:
    samples = list(open_log(log).samples())
    return np.array([s.q_m for s in samples]), np.array([s.tau_n for s in samples])


@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_each_experiment_runs_to_its_end_within_its_limits(tmp_path, capsys, name):
    code, d, log = run(tmp_path, capsys, name)
    definition = EXPERIMENTS[name]
    assert code == 0 and d["stop_kind"] == "request" and d["board_disabled"]
    assert d["board_time_s"] <= definition.max_duration_s + 1.0 / load_config().rate_hz
    meta = open_log(log).metadata()
    logged = json.loads(meta["experiment"]["definition"])
    assert logged["name"] == name and logged["identifies"] == list(definition.identifies)
    assert float(meta["experiment"]["added_mass_kg"]) == 0.0
    q, tau = signals(log)
    assert np.nanmax(np.abs(tau)) <= definition.force_range_n + 1e-12
    assert np.ptp(q[:, 0]) > 5e-4  # cart 1 moved
    if name in ("velocity", "gap", "bump"):
        assert np.ptp(q[:, 1]) > 2e-4  # and pushed cart 2 through the backlash


def test_breakaway_ramps_find_cart_1s_coulomb_level(tmp_path, capsys):
    """On the sim rig the force at which cart 1 starts to move is its Coulomb level (plant.fc1),
    in both directions: the ramp is slow enough to read it."""
    _, _, log = run(tmp_path, capsys, "breakaway")
    samples = list(open_log(log).samples())
    move = np.array([s.xi[2] for s in samples])
    q, tau = signals(log)
    count = 1.0 / load_config().encoder.counts_per_m
    ramps = [
        i for i, m in enumerate(EXPERIMENTS["breakaway"].moves) if type(m).__name__ == "BreakAway"
    ]
    onsets = []
    for index in ramps:
        at = np.nonzero(move == index)[0]
        moved = np.nonzero(np.abs(q[at, 0] - q[at[0], 0]) > 2.5 * count)[0]
        onsets.append(abs(tau[at[moved[0]] - 1]))
    assert len(onsets) == 6
    assert np.all(np.abs(np.array(onsets) - load_config().plant.fc1) < 0.03), onsets


def test_an_added_mass_is_logged_and_simulated(tmp_path, capsys):
    _, _, plain = run(tmp_path, capsys, "chirp")
    code, _, heavy = run(tmp_path / "..", capsys, "chirp", "--added-mass-kg", "0.5")
    assert code == 0
    assert float(open_log(heavy).metadata()["experiment"]["added_mass_kg"]) == 0.5
    # the same chirp moves a heavier cart less
    assert np.ptp(signals(heavy)[0][:, 0]) < 0.9 * np.ptp(signals(plain)[0][:, 0])


def test_an_experiment_that_would_leave_the_travel_never_moves(tmp_path, capsys):
    near_the_end = tmp_path / "rig.toml"
    near_the_end.write_text("[setpoint]\nqdo = 0.08\n")  # the sim's carts start near +0.1 m
    code, d, log = run(tmp_path, capsys, "velocity", "--config", str(near_the_end))
    assert code == 6 and d["stop_kind"] == "travel"
    assert "would leave the travel" in d["stop_reason"] and "nothing was moved" in d["stop_reason"]
    _, tau = signals(log)
    assert np.all(np.nan_to_num(tau) == 0.0)


def test_an_experiment_stops_at_its_margin_from_the_travel_limit(tmp_path, capsys):
    """Cart 1 has room for its passes, but cart 2, pushed ahead of it, comes within 5 mm of the
    limit: the experiment stops there, at zero force."""
    tight = tmp_path / "rig.toml"
    tight.write_text("[setpoint]\nqdo = 0.065\n")
    code, d, log = run(tmp_path, capsys, "velocity", "--config", str(tight))
    assert code == 6 and "came within" in d["stop_reason"] and "cart 2" in d["stop_reason"]
    q, tau = signals(log)
    assert np.max(q[:, 1]) < load_config().safety.travel_max_m
    assert tau[-1] == 0.0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--added-mass-kg", "-1"], "--added-mass-kg must be in [0, 100) kg"),
        (["--backend", "serial", "--sim-plant", "x.toml"], "--sim-plant is for --backend sim"),
    ],
)
def test_bad_experiment_arguments_are_clear_errors(capsys, args, message):
    code = main(["identify", "run", "chirp", "--no-log", *args])
    err = capsys.readouterr().err
    assert code == 2 and message in err


def test_the_plan_lists_every_experiment_within_the_rig_time_budget(capsys):
    assert main(["identify", "plan", "--json"]) == 0
    plan = json.loads(capsys.readouterr().out)
    rows = plan["experiments"]
    assert [r["name"] for r in rows] == list(EXPERIMENTS)
    total = sum(r["max_duration_s"] for r in rows) + EXPERIMENTS["chirp"].max_duration_s
    assert total <= RIG_TIME_S
    # the steps a program runs: every experiment, then the chirp again with the added mass
    steps = plan["steps"]
    assert [s["experiment"] for s in steps] == [*EXPERIMENTS, "chirp"]
    assert [s["step"] for s in steps] == list(range(1, len(steps) + 1))
    assert sum(s["max_duration_s"] for s in steps) == pytest.approx(total)
    mass = plan["recommended_added_mass_kg"]
    assert mass > 0 and [s["added_mass_kg"] for s in steps] == [0.0] * len(EXPERIMENTS) + [mass]
    assert steps[-1]["args"] == ["identify", "run", "chirp", "--added-mass-kg", f"{mass:g}"]
    assert "brass weights" in steps[-1]["before"] and "take them off" in steps[-1]["before"]
    for step in steps:  # the room cart 1 needs: the experiment's own reach and the margin
        below, above = EXPERIMENTS[step["experiment"]].reach_m()
        assert step["pose"]["cart1_room_below_m"] > below
        assert step["pose"]["cart1_room_above_m"] > above
    assert "ecp-rt zero" in plan["zero_pose"]


@pytest.mark.parametrize("distance", [0.03, -0.002])
def test_a_track_path_ends_at_its_distance_at_rest(distance):
    move = Track(distance, 0.05)
    ctx = MoveContext(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    end = move.duration_s()
    assert move._path(end) == (pytest.approx(distance), 0.0)
    offsets = [move._path(t)[0] for t in np.linspace(0.0, end, 200)]
    assert np.all(np.diff(offsets) * np.sign(distance) >= -1e-15)  # monotone
    ctx.t = end + move.settle_s
    assert move.force(ctx) is None


def test_replay_of_an_experiment_says_there_is_no_controller(tmp_path, capsys):
    _, _, log = run(tmp_path, capsys, "chirp")
    assert main(["replay", str(log)]) == 2
    err = capsys.readouterr().err
    assert "identification experiment" in err and "identify fit" in err
