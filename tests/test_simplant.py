"""The simulated rig apart from the model: plant.force_scale (the plant multiplies, the HAL
divides) and ``--sim-plant`` (the board simulates a rig the log never reveals)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ecp_rt.cli.main import main
from ecp_rt.config import load_config
from ecp_rt.control.registry import make_controller
from ecp_rt.hal.board import Units
from ecp_rt.log.reader import open_log
from ecp_rt.plant.scenarios import SCENARIOS
from ecp_rt.plant.sim_plant import load_sim_plant
from ecp_rt.plant.simulated import SimulatedPlant
from ecp_rt.studies.scenarios import metrics, run_closed_loop

AT_REST = [0.0, 0.0, 0.0, 0.0, 0.0]  # cart 1 free in the centre of the gap, both at rest


def trajectory(cfg, force: float, n: int = 300) -> np.ndarray:
    plant = SimulatedPlant(cfg, x0=AT_REST)
    out = []
    for _ in range(n):
        plant.step(force)
        out.append(plant.state)
    return np.array(out)


def test_the_plant_delivers_force_scale_newtons_per_newton_commanded() -> None:
    cfg = load_config().with_overrides({"initial": {"x0": AT_REST}})
    scaled = cfg.with_overrides({"plant": {"force_scale": 1.25}})
    assert trajectory(scaled, 0.8) == pytest.approx(trajectory(cfg, 1.0), abs=1e-12)
    assert np.max(np.abs(trajectory(scaled, 0.8) - trajectory(cfg, 0.8))) > 1e-4
    # the amplifier's limit is on the command: a saturated command delivers force_scale x limit
    limit = cfg.force_limit_n
    half = cfg.with_overrides({"plant": {"force_scale": 0.5}})
    assert trajectory(half, 2 * limit, 5) == pytest.approx(trajectory(cfg, limit / 2, 5), abs=1e-12)


def test_the_hal_divides_the_force_by_the_scale_then_limits_the_command() -> None:
    units = Units(load_config().with_overrides({"plant": {"force_scale": 1.25}}))
    assert units.safe_force(1.0) == pytest.approx(0.8)
    assert units.safe_force(-20.0) == -units.force_limit_n
    assert units.safe_force(float("nan")) == 0.0


def test_a_known_force_scale_is_compensated_in_the_closed_loop() -> None:
    cfg = load_config()
    known = cfg.with_overrides({"plant": {"force_scale": 1.3}})
    unperturbed = SCENARIOS["unperturbed"]
    base = metrics(run_closed_loop(cfg, make_controller("hinf", cfg), unperturbed, 3.0))
    same = metrics(run_closed_loop(known, make_controller("hinf", known), unperturbed, 3.0))
    assert same["settling_time_s"] == pytest.approx(base["settling_time_s"], abs=2e-3)
    assert same["iae_m_s"] == pytest.approx(base["iae_m_s"], rel=1e-6)


HIDDEN = (
    "[plant]\nfc1 = 0.4321\nc = 0.0123\nforce_scale = 0.8765\n[simulation]\nnoise_std_m = 2e-6\n"
)


def test_a_sim_plant_run_logs_its_digest_never_its_values(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rig = tmp_path / "hidden.toml"
    rig.write_text(HIDDEN)
    log = tmp_path / "run.mcap"
    args = ["run", "--fast", "--duration", "1", "--json", "--log", str(log)]
    assert main([*args, "--sim-plant", str(rig)]) == 0
    capsys.readouterr()
    loaded = load_sim_plant(rig, load_config())
    meta = open_log(log).metadata()
    assert meta["run"]["sim_plant_sha256"] == loaded.sha256
    raw = log.read_bytes()
    for value in ("0.4321", "0.0123", "0.8765", "hidden.toml"):
        assert value.encode() not in raw
    assert json.loads(meta["config"]["json"])["plant"]["c"] == load_config().plant.c
    # and the board did simulate the hidden rig: the same command differs from the model's run
    plain = tmp_path / "plain.mcap"
    assert main(["run", "--fast", "--duration", "1", "--json", "--log", str(plain)]) == 0
    capsys.readouterr()
    hidden_q = [s.q_m for s in open_log(log).samples()]
    plain_q = [s.q_m for s in open_log(plain).samples()]
    assert hidden_q != plain_q


@pytest.mark.parametrize(
    ("text", "args", "message"),
    [
        ("[plant]\nm1 = 1.0\n", ["--backend", "serial"], "--sim-plant is for --backend sim"),
        ("[loop]\nrate_hz = 500.0\n", [], "section [loop] is not for a simulated rig"),
        ("[plant]\nmass = 1.0\n", [], "mass"),
        ("[plant]\nm1 = -1.0\n", [], "m1"),
        ("[plant\n", [], "not valid TOML"),
    ],
)
def test_a_bad_sim_plant_file_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, args: list[str], message: str
) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text(text)
    fast = [] if args else ["--fast"]
    code = main(["run", *fast, "--duration", "1", "--no-log", "--sim-plant", str(rig), *args])
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err


def test_a_missing_sim_plant_file_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    missing = tmp_path / "nope.toml"
    assert main(["run", "--fast", "--duration", "1", "--no-log", "--sim-plant", str(missing)]) == 2
    err = capsys.readouterr().err
    assert "nope.toml" in err and "file not found" in err
