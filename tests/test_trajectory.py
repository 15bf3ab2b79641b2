"""Reference trajectories for cart 2 (ecp_rt.control.trajectory): shapes, the command-line form,
the checks before a start, and controllers that follow them (H-infinity, PID, PI), in simulation
and in a daemon run whose log replays exactly."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from ecp_rt.cli.main import main
from ecp_rt.config import load_config
from ecp_rt.control.registry import make_controller
from ecp_rt.control.trajectory import (
    FORCE_SHARE,
    check_reference,
    chirp,
    feedforward_force_n,
    move,
    parse_reference,
    pwl,
    ramp,
    reference_from_spec,
    sine,
    step,
)
from ecp_rt.errors import UsageError
from ecp_rt.log.reader import open_log
from ecp_rt.log.replay import replay
from ecp_rt.plant.scenarios import SCENARIOS
from ecp_rt.studies.scenarios import run_closed_loop
from ecp_rt.studies.tracking import lag_s, tracking_metrics

ALL = {
    "step": step(0.01, 1.0, reps=2),
    "step-shaped": step(-0.01, 1.0, reps=2, rise_s=0.4),
    "ramp": ramp(0.01, 0.02, 0.5, reps=2),
    "sine": sine(0.005, 0.5, cycles=2),
    "chirp": chirp(0.004, 0.2, 2.0, 6.0),
    "pwl": pwl([(0, 0), (1, 0.01), (2, 0.01), (3.5, -0.005)]),
    "move": move(0.01, 0.5, start_m=-0.002),
}


def _derivative(f, t: float, h: float = 1e-6) -> float:
    return (f(t + h) - f(t - h)) / (2 * h)


@pytest.mark.parametrize("name", ALL)
def test_velocity_and_acceleration_are_the_offsets_derivatives(name: str) -> None:
    tr = ALL[name]
    rng = np.random.default_rng(1)
    for t in rng.uniform(0.01, tr.duration_s - 0.01, 200):
        p = tr.at(t)
        v = _derivative(lambda s: tr.at(s).offset, t)
        if abs(v - p.velocity) > 1e-6:  # only at a corner of a ramp, a pwl or a jump of a step
            assert name in ("ramp", "pwl", "step")
            continue
        a = _derivative(lambda s: tr.at(s).velocity, t)
        if name not in ("ramp", "pwl"):
            assert a == pytest.approx(p.acceleration, abs=1e-4)


@pytest.mark.parametrize("name", ALL)
def test_at_rest_before_and_holding_after(name: str) -> None:
    tr = ALL[name]
    assert tuple(tr.at(-0.5)) == (0.0, 0.0, 0.0)
    end = tr.at(tr.duration_s + 3.0)
    assert end.velocity == end.acceleration == 0.0
    assert end.offset == pytest.approx(tr.at(tr.duration_s - 1e-9).offset, abs=1e-6)


def test_shapes_as_ecp_defines_them() -> None:
    s = step(0.01, 2.0, reps=3)
    assert [s.at(t).offset for t in (0.0, 1.9, 2.1, 3.9, 4.1, 11.9)] == [0.01, 0.01, 0, 0, 0.01, 0]
    assert s.duration_s == 12.0
    shaped = step(0.01, 2.0, rise_s=0.5)
    assert shaped.at(0.25).offset == pytest.approx(0.005) and shaped.at(0.5).offset == 0.01
    r = ramp(0.01, 0.02, 1.0)  # 0.5 s up, 1 s dwell, 0.5 s down, 1 s dwell
    assert [r.at(t).offset for t in (0.25, 1.0, 1.75, 2.5)] == pytest.approx(
        [0.005, 0.01, 0.005, 0]
    )
    assert r.duration_s == 3.0 and r.at(0.25).velocity == 0.02 and r.at(1.75).velocity == -0.02
    w = sine(0.005, 0.5, cycles=3)
    assert w.duration_s == 6.0 and w.at(0.5).offset == pytest.approx(0.005)
    c = chirp(0.004, 1.0, 3.0, 4.0)  # instantaneous frequency 1 Hz at the start, 3 Hz at the end
    assert c.at(0.0).velocity == pytest.approx(0.004 * 2 * math.pi * 1.0)
    assert c.at(4.0 - 1e-9).velocity / math.cos(2 * math.pi * (4.0 + 4.0)) == pytest.approx(
        0.004 * 2 * math.pi * 3.0, rel=1e-6
    )
    p = pwl([(0, 0), (2, 0.01)])
    assert p.at(1.0) == (0.005, 0.005, 0.0)
    m = move(0.01, 0.5, start_m=-0.002)  # from -2 mm to +10 mm in 0.5 s, then held
    assert m.at(0.0).offset == -0.002 and m.at(0.25).offset == pytest.approx(0.004)
    assert m.at(10.0) == (0.01, 0.0, 0.0) and m.duration_s == 0.5


def test_the_command_line_form_and_the_logged_spec_give_the_same_path(tmp_path: Path) -> None:
    f = tmp_path / "path.csv"
    f.write_text("time_s,offset_m\n# a comment\n0,0\n1,0.01\n\n3,-0.002\n")
    for text in (
        "step:size_m=0.01,dwell_s=2,reps=3,rise_s=0.2",
        "ramp:size_m=-0.01,speed_m_s=0.02,dwell_s=1,reps=2",
        "sine:amplitude_m=0.005,freq_hz=0.5,cycles=5",
        "chirp:amplitude_m=0.005,f0_hz=0.2,f1_hz=2,duration_s=20",
        f"pwl:file={f}",
    ):
        tr = parse_reference(text)
        back = reference_from_spec(json.loads(json.dumps(tr.spec())))
        again = parse_reference(json.dumps(tr.spec()))
        for t in np.linspace(-1, tr.duration_s + 1, 97):
            assert back.at(t) == tr.at(t) == again.at(t)
    assert parse_reference(f"pwl:file={f}").at(2.0).offset == pytest.approx(0.004)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("bogus", "unknown kind 'bogus'"),
        ("step:size_m=0.01", "step needs dwell_s"),
        ("step:size=0.01,dwell_s=1", "step has no key 'size'"),
        ("step:size_m=abc,dwell_s=1", "size_m='abc' is not a number"),
        ("step:size_m=0.01,dwell_s=0", "dwell_s must be a finite number > 0"),
        ("step:size_m=0.01,dwell_s=1,reps=2.5", "reps must be a whole number"),
        ("step:size_m=0.01,dwell_s=1,rise_s=2", "rise_s 2 s is longer than dwell_s"),
        ("step:size_m=nan,dwell_s=1", "size_m must be a finite number"),
        ("ramp:size_m=0,speed_m_s=1,dwell_s=1", "size_m must not be 0"),
        ("sine:amplitude_m=0.01,freq_hz=-1", "freq_hz must be a finite number > 0"),
        ("sine:amplitude_m", "expected key=value"),
        ("pwl:points=3", "pwl takes one key, file=PATH"),
        ("pwl:file=/nonexistent/path.csv", "cannot read pwl file"),
        ('{"kind": "pwl", "points": [[0, 0]]}', "needs at least 2 points"),
        ('{"kind": "pwl", "points": [[0, 0], [0, 1]]}', "times must increase"),
        ('{"kind": "pwl", "points": [[1, 0], [2, 1]]}', "starts at time 0"),
        ('{"kind": "sine"', "not a JSON object"),
    ],
)
def test_bad_references_are_refused_with_what_is_wrong(text: str, message: str) -> None:
    with pytest.raises(UsageError, match=message.replace("(", r"\(").replace(")", r"\)")):
        parse_reference(text)


def test_a_pwl_file_with_a_bad_row_names_the_line(tmp_path: Path) -> None:
    f = tmp_path / "bad.csv"
    f.write_text("0,0\n1,0.01\n2,oops\n")
    with pytest.raises(UsageError, match="line 3"):
        parse_reference(f"pwl:file={f}")


def test_checks_before_the_start_travel_and_force() -> None:
    cfg = load_config(None)
    check_reference(sine(0.01, 0.5), cfg)  # well inside the travel, a fraction of the force
    room = cfg.safety.travel_max_m - cfg.qdo
    with pytest.raises(UsageError, match=r"cart 2's set point .* outside the travel"):
        check_reference(step(room, 1.0), cfg)
    # cart 1 sits below cart 2 (qdi < qdo): a path down hits its travel first
    low = cfg.qdi - cfg.plant.c / 2 - cfg.safety.travel_min_m
    with pytest.raises(UsageError, match="cart 1's set point"):
        check_reference(step(-(low - 0.004), 1.0), cfg)
    fast = sine(0.01, 4.0)
    need = feedforward_force_n(fast, cfg)
    p = cfg.plant
    expected = (p.m1 + p.m2) * 0.01 * (2 * math.pi * 4.0) ** 2  # the peak acceleration's force
    assert expected < need <= expected + p.fc1 + p.fc2 + (p.sigma01 + p.sigma02) * 0.26
    assert need > FORCE_SHARE * cfg.force_limit_n
    with pytest.raises(UsageError, match=r"needs \d+\.\d\d N to follow"):
        check_reference(fast, cfg)


def _tracking(controller: str, reference, seconds: float):
    cfg = load_config(None).with_overrides({"initial": {"x0": [0.0] * 5}}, "at rest")
    ctl = make_controller(controller, cfg)
    ctl.set_reference(reference)
    return cfg, run_closed_loop(cfg, ctl, SCENARIOS["unperturbed"], seconds)


@pytest.mark.parametrize("controller", ["hinf", "pid"])
def test_controllers_follow_a_step_sequence(controller: str) -> None:
    ref = step(0.01, 3.0, reps=2, rise_s=0.3)
    cfg, tr = _tracking(controller, ref, 13.0)
    start = cfg.controller.setpoint_ramp_s if controller == "hinf" else 0.0
    t = tr.t
    expected = np.array([cfg.qdo + ref.at(s - start).offset for s in t])
    assert np.array_equal(tr.ref[:, 1], expected)  # the set point the controller logged
    cart2 = tr.x[:, 2] + cfg.qdo
    # at the end of each dwell the H-infinity controller has cart 2 within the settling band;
    # the PID (a weaker baseline, docs/results.md) has it at least half way there
    tol = 0.5e-3 if controller == "hinf" else 0.5 * 0.01
    for t_end in (3.0, 6.0, 9.0, 12.0):
        i = int(np.searchsorted(t, start + t_end)) - 1
        assert abs(cart2[i] - expected[i]) < tol, (controller, t_end, cart2[i], expected[i])
    if controller == "hinf":  # cart 1's set point moves with cart 2's, within half the gap
        offset = tr.ref[:, 0] - tr.ref[:, 1] - (cfg.qdi - cfg.qdo)
        assert np.all(np.abs(offset) <= cfg.plant.c / 2 + 1e-12)
    else:
        assert np.all(np.isnan(tr.ref[:, 0]))


def test_the_h_infinity_controller_follows_a_sinusoid() -> None:
    ref = sine(0.005, 0.5, cycles=4)
    cfg, tr = _tracking("hinf", ref, 9.0)
    start = cfg.controller.setpoint_ramp_s
    late = (tr.t > start + 2.0) & (tr.t < start + 8.0)  # whole cycles after the first
    x = tr.x[late, 2]  # cart 2's offset from qdo
    r = tr.ref[late, 1] - cfg.qdo
    lag = lag_s(x, r, cfg.rate_hz)
    gain = (x.max() - x.min()) / (r.max() - r.min())
    assert 0.0 < lag < 0.25 * 2.0, lag  # behind the path, by less than a quarter period
    assert 0.7 < gain < 1.3, gain  # cart 2 swings about as far as the path


def test_set_reference_mid_run_starts_from_the_next_step() -> None:
    cfg = load_config(None)
    ctl = make_controller("pid", cfg)
    for _ in range(100):
        ctl.step(cfg.qdi, cfg.qdo)
    ctl.set_reference(step(0.01, 1.0))
    assert ctl.step(cfg.qdi, cfg.qdo).ref[1] == cfg.qdo + 0.01
    ctl.set_reference(None)
    assert ctl.step(cfg.qdi, cfg.qdo).ref[1] == cfg.qdo


def test_a_daemon_run_follows_logs_and_replays_its_reference(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "ref.mcap"
    spec = "step:size_m=-0.008,dwell_s=1,reps=1,rise_s=0.2"
    code = main(["run", "--fast", "--duration", "3", "--log", str(log), "--reference", spec])
    assert code == 0, capsys.readouterr().err
    r = open_log(log)
    assert json.loads(r.metadata()["design"]["reference"]) == parse_reference(spec).spec()
    samples = list(r.samples())
    cfg = load_config(None)
    targets = {round(s.r_m[1] - cfg.qdo, 9) for s in samples if not math.isnan(s.r_m[1])}
    assert -0.008 in targets and 0.0 in targets
    rep = replay(log)
    # exact: the replay follows the logged reference (without it the forces would differ)
    assert rep.samples == 3000 and rep.max_abs_force_diff_n == 0.0


def test_a_reference_that_leaves_the_travel_never_opens_the_board(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "never.mcap"
    wide = "sine:amplitude_m=0.5,freq_hz=0.1"
    code = main(["run", "--fast", "--duration", "1", "--log", str(log), "--reference", wide])
    err = capsys.readouterr().err
    assert code == 2 and "outside the travel" in err and "nothing was moved" in err
    assert not log.exists()


def test_lag_is_the_delay_of_the_best_match() -> None:
    rate = 1000.0
    t = np.arange(4000) / rate
    r = np.sin(2 * np.pi * 0.5 * t)
    assert lag_s(np.sin(2 * np.pi * 0.5 * (t - 0.123)), r, rate) == pytest.approx(0.123)
    assert lag_s(r, r, rate) == 0.0


def test_tracking_metrics_of_a_step_sequence() -> None:
    cfg = load_config(None)
    m = tracking_metrics(cfg, "hinf", step(0.01, 3.0, reps=2, rise_s=0.3))
    assert m["steps_reached"] == [4, 4]  # every step ends within 0.5 mm (see the test above)
    assert 0.0 < m["rms_error_m"] < m["max_error_m"] <= 0.01 + 1e-3
    assert 0.0 < m["peak_force_n"] <= cfg.force_limit_n


def test_a_reference_set_from_where_the_old_one_is_goes_on_without_a_jump() -> None:
    cfg = load_config(None)
    ramp = round(cfg.controller.setpoint_ramp_s * cfg.rate_hz)
    for when in (ramp // 10, ramp + 700):  # within the soft start, and while a sine runs
        ctl = make_controller("hinf", cfg)
        ctl.set_reference(sine(0.005, 0.5, cycles=3))
        r2 = []
        for n in range(ramp + 2000):
            if n == when:
                ctl.set_reference(move(0.004, 0.3, ctl.reference_offset()))
            r2.append(ctl.step(cfg.qdi, cfg.qdo - 0.02).ref[1])
        steps = np.abs(np.diff(r2))
        # no step of the set point larger than the sine's own (2 pi f A / rate) or the soft start's
        assert steps.max() < 2 * math.pi * 0.5 * 0.005 / cfg.rate_hz * 1.5 + 1e-4, (
            when,
            steps.max(),
        )
        assert r2[-1] == pytest.approx(cfg.qdo + 0.004)
