"""The paper's experiments in simulation (default rig, paper's initial conditions).

With the paper's controller structure (``PAPER_STRUCTURE``), the weights and gains were chosen with
bench/scan_design.py for robustness over a set of plant and initial-condition perturbations
(docs/design.md section 7); most tests here check those targets on the nominal rig and on a few of
those perturbations. The defaults add the soft start, the contact set point and the integral's
dead band and reset, chosen on the population sweep (docs/design.md section 8); the last test
checks them against their nominal targets.
"""

import numpy as np
import pytest

from ecp_rt.config import PAPER_STRUCTURE, load_config
from ecp_rt.control.registry import make_controller
from ecp_rt.design.hinf import design_from_config
from ecp_rt.plant.scenarios import SCENARIOS
from ecp_rt.studies.scenarios import metrics, run_closed_loop, settling_time, simulate
from ecp_rt.sweep.metrics import run_metrics

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cfg():
    return load_config().with_overrides(PAPER_STRUCTURE)


@pytest.fixture(scope="module")
def runs(cfg):
    des = design_from_config(cfg)
    out = {}
    for scenario in ("unperturbed", "perturbed"):
        for name in ("hinf", "hinf-nominal", "pi-paper"):
            trace = run_closed_loop(cfg, make_controller(name, cfg, des), SCENARIOS[scenario], 10.0)
            out[(scenario, name)] = (trace, metrics(trace))
    return out


def test_settling_time_definition():
    t = np.arange(10) * 0.1
    err = np.array([5, 4, 0.1, 0.9, 0.1, 0, 0, 0, 0, 0]) * 1e-3  # mm -> m
    assert settling_time(t, err) == pytest.approx(0.4)
    assert settling_time(t, np.full(10, 1.0)) is None
    assert settling_time(t, np.zeros(10)) == 0.0


def test_hinf_unperturbed_meets_paper_targets(runs, cfg):
    _, m = runs[("unperturbed", "hinf")]
    assert m["settling_time_s"] is not None and m["settling_time_s"] <= 3.1
    assert m["final_error_m"] <= 1e-4
    assert m["peak_force_n"] <= cfg.force_limit_n


def test_hinf_settles_faster_than_nominal(runs):
    hinf = runs[("unperturbed", "hinf")][1]["settling_time_s"]
    nominal = runs[("unperturbed", "hinf-nominal")][1]["settling_time_s"]
    assert hinf is not None
    assert nominal is None or hinf < nominal


def test_perturbed_hinf_beats_pi_by_three(runs):
    hinf = runs[("perturbed", "hinf")][1]["rms_error_m"]
    pi = runs[("perturbed", "pi-paper")][1]["rms_error_m"]
    assert 3.0 * hinf <= pi


def test_trace_is_consistent(runs, cfg):
    trace, m = runs[("perturbed", "hinf")]
    n = int(10.0 * cfg.rate_hz)
    assert trace.t.size == n and trace.xi.shape == (n, 5)
    assert np.all(np.abs(trace.tau) <= cfg.force_limit_n)
    assert np.allclose(trace.tau_d + trace.u, trace.tau_cmd)
    # quantized measurements: within one count of the true positions (no noise by default)
    cpm = cfg.encoder.counts_per_m
    true_q = np.column_stack([trace.x[:, 0] + cfg.qdi, trace.x[:, 2] + cfg.qdo])
    assert np.max(np.abs(trace.y - true_q)) <= 0.5 / cpm + 1e-12
    assert m["duration_s"] == pytest.approx(10.0)


@pytest.mark.parametrize(
    "override",
    [
        {"plant": {"fc1": 0.40, "fc2": 0.27}},
        {"plant": {"m1": 1.45, "k": 330.0}},
        {"initial": {"x0": [-0.01, 0.0, 0.0, 0.01, 0.0]}},
    ],
    ids=["friction+33%", "m1+12%,k-18%", "small-x0"],
)
def test_hinf_reaches_set_point_under_perturbation(cfg, override):
    """Designed for the nominal rig, run on a perturbed one: still within 0.5 mm by 3.1 s."""
    des = design_from_config(cfg)
    perturbed = cfg.with_overrides(override)
    m = metrics(
        run_closed_loop(
            perturbed, make_controller("hinf", perturbed, des), SCENARIOS["unperturbed"], 10.0
        )
    )
    assert m["settling_time_s"] is not None and m["settling_time_s"] <= 3.1
    assert m["final_error_m"] <= 1e-4


@pytest.mark.parametrize(("scenario", "settle_s"), [("unperturbed", 1.5), ("perturbed", 2.5)])
def test_the_defaults_meet_their_nominal_targets(scenario: str, settle_s: float) -> None:
    """The defaults on the nominal rig over 20 s: within 0.5 mm for good by ``settle_s`` with at
    least 0.1 mm to spare over the last 5 s, at most 5 mm past the set point, at most 5 N. These
    are the targets the defaults were chosen for (on the population, docs/design.md section 8)."""
    cfg = load_config()
    t, x4, force = simulate(cfg, make_controller("hinf", cfg), scenario, 20.0)
    m = run_metrics(t, x4, force)
    assert m.settling_time_s is not None and m.settling_time_s <= settle_s
    assert m.band_margin_m >= 1e-4 and m.overshoot_m <= 5e-3 and m.peak_force_n <= 5.0
