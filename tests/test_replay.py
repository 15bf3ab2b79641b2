"""Replay: bit-exact with the logged config and design, what-if with another config or
controller."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ecp_rt.cli.main import main
from ecp_rt.errors import LogError
from ecp_rt.log.reader import decode_array, open_log
from ecp_rt.log.replay import replay
from ecp_rt.log.runlog import coefficients_from_log, design_from_log, logged_config
from ecp_rt.log.writer import McapLogger, encode_array


def fast_run(path: Path, *extra: str) -> None:
    assert main(["run", "--fast", "--duration", "3", "--log", str(path), "--json", *extra]) == 0


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("replay")
    out = {}
    for name in ("hinf", "hinf-nominal", "pi-paper"):
        out[name] = d / f"{name}.mcap"
        fast_run(out[name], "--controller", name, "--scenario", "perturbed")
    out["500hz"] = d / "500hz.mcap"
    fast_run(out["500hz"], "--rate", "500")
    return out


@pytest.mark.parametrize("name", ["hinf", "hinf-nominal", "pi-paper", "500hz"])
def test_replay_with_the_logged_config_is_bit_exact(logs: dict[str, Path], name: str) -> None:
    res = replay(logs[name])
    n_ctl = [e for e in open_log(logs[name]).events() if e.kind == "shutdown"][-1].detail[
        "control_ticks"
    ]
    assert res.samples == n_ctl > 0
    assert res.max_abs_force_diff_n == 0.0 and res.exact and res.position_mismatches == 0
    assert res.design_source == ("none" if name == "pi-paper" else "log")
    assert res.logged_peak_force_n == res.replayed_peak_force_n > 0


@pytest.mark.slow
def test_replay_with_another_config_shows_the_difference(
    logs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    other = tmp_path / "other.toml"
    other.write_text("[design]\nrho = 300.0\n[loop]\nrate_hz = 2000.0\n")
    assert (
        main(
            [
                "replay",
                str(logs["hinf"]),
                "--config",
                str(other),
                "--json",
                "--plot",
                str(tmp_path / "fig"),
            ]
        )
        == 0
    )
    d = json.loads(capsys.readouterr().out)
    assert d["design_source"] == "recomputed" and not d["exact"]
    assert (
        d["max_abs_force_diff_n"] > 0.01
        and d["rms_force_diff_n"] > 0
        and d["max_diff_t_board_s"] is not None
    )
    assert any("logged rate 1000 Hz" in n for n in d["notes"])  # the replay runs at the logged rate
    assert len(d["plots"]) == 3 and all(Path(p).exists() for p in d["plots"])


def test_replay_with_another_controller(logs: dict[str, Path]) -> None:
    res = replay(logs["hinf"], controller="hinf-nominal")
    assert (
        res.controller == "hinf-nominal"
        and res.design_source == "log"
        and res.max_abs_force_diff_n > 0
    )
    # a PI log has no H-infinity design: computed from its config
    res = replay(logs["pi-paper"], controller="hinf")
    assert res.design_source == "recomputed" and res.samples > 0


def test_design_is_rebuilt_exactly_and_tampering_is_detected(logs: dict[str, Path]) -> None:
    r = open_log(logs["hinf"])
    meta = r.metadata()["design"]
    cfg = logged_config(r)
    design = design_from_log(meta, cfg)
    assert np.array_equal(design.P, decode_array(meta["P"])) and design.gamma == json.loads(
        meta["gamma"]
    )
    tampered = dict(meta, A=encode_array(decode_array(meta["A"]) * 1.0000001))
    with pytest.raises(LogError, match="matrix A"):
        design_from_log(tampered, cfg)
    with pytest.raises(LogError, match="lacks 'Z'"):
        design_from_log({k: v for k, v in meta.items() if k != "Z"}, cfg)


def test_replay_steps_on_the_logged_filter_not_a_recomputed_one(
    logs: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A machine whose matrix exponential rounds differently (simulated by nudging it) still replays
    exactly."""
    import ecp_rt.control.controllers as control

    exact_zoh = control.zoh_discretize
    monkeypatch.setattr(
        control, "zoh_discretize", lambda F, dt: tuple(m * (1 + 1e-12) for m in exact_zoh(F, dt))
    )
    res = replay(logs["hinf"])
    assert res.design_source == "log" and res.exact and not res.notes
    # the nudge is real: a filter recomputed here differs from the logged one
    r = open_log(logs["hinf"])
    recomputed = control.filter_coefficients(
        design_from_log(r.metadata()["design"], logged_config(r)), logged_config(r), 1000.0
    )
    assert not np.array_equal(recomputed.Phi, decode_array(r.metadata()["design"]["Phi"]))


def test_logged_filter_is_checked(logs: dict[str, Path]) -> None:
    meta = open_log(logs["hinf"]).metadata()["design"]
    coeffs = coefficients_from_log(meta)
    assert coeffs is not None and coeffs.rate_hz == 1000.0 and coeffs.spectral_radius < 1.0
    assert (
        coefficients_from_log(
            {k: v for k, v in meta.items() if k not in ("Phi", "Gamma", "GammaL", "K_total")}
        )
        is None
    )
    with pytest.raises(LogError, match="lacks 'GammaL'"):
        coefficients_from_log({k: v for k, v in meta.items() if k != "GammaL"})
    unstable = dict(meta, Phi=encode_array(decode_array(meta["Phi"]) * 2.0))
    with pytest.raises(LogError, match="not stable"):
        coefficients_from_log(unstable)
    with pytest.raises(LogError, match="5x2"):
        coefficients_from_log(dict(meta, GammaL=encode_array(np.zeros((2, 5)))))


def test_cli_replay_text(logs: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", str(logs["hinf"])]) == 0
    out = capsys.readouterr().out
    assert "bit-exact" in out and "force diff max 0 N" in out


def test_a_log_not_written_by_the_daemon(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "plain.mcap"
    with McapLogger(path):
        pass
    assert main(["replay", str(path)]) == 4
    assert "no 'config' metadata" in capsys.readouterr().err
