"""The paper's reported figures next to the simulated ones: ``ecp-rt report`` (writes
docs/results.md)."""

from __future__ import annotations

import platform
from dataclasses import dataclass, replace

import numpy as np

from ecp_rt import __version__
from ecp_rt.config import PAPER_STRUCTURE, RigConfig
from ecp_rt.control.registry import CONTROLLERS, make_controller
from ecp_rt.design.hinf import DesignModel, design_from_config, design_model, gamma_min
from ecp_rt.design.model import smooth_eta_scale, smooth_force
from ecp_rt.plant.scenarios import SCENARIOS
from ecp_rt.progress import Heartbeat, Progress
from ecp_rt.studies.scenarios import Trace, metrics, run_closed_loop, simulate
from ecp_rt.studies.tracking import AFTER_S, STEP_BAND_M, tracking_table
from ecp_rt.sweep.engine import SweepResult, execute
from ecp_rt.sweep.metrics import run_metrics
from ecp_rt.sweep.spec import Sweep
from ecp_rt.sweep.table import SUCCESS_WITHIN_S, summary

PAPER_LAMBDA = (0.01, 0.1, 0.01)  # the paper's lambda1, lambda2, lambda3
PAPER_HINF = "hinf, paper's structure"  # hinf with PAPER_STRUCTURE over the configuration
TARGETS_S = 20.0  # the strict nominal figures: last entry into the band over this long
# The nominal targets: settling (last entry into +-0.5 mm) per scenario, margin to the band over
# the last 5 s, overshoot past the set point, peak force.
NOMINAL_TARGETS = {"unperturbed": 1.5, "perturbed": 2.5}
TARGET_MARGIN_M, TARGET_OVERSHOOT_M, TARGET_PEAK_N = 1e-4, 5e-3, 5.0

# What the paper reports (section 4.3/4.4, Fig. 6-8); None where it gives no number.
PAPER: dict[tuple[str, str], dict[str, float | None]] = {
    ("unperturbed", "hinf"): {"settling_time_s": 3.1, "peak_force_n": 4.9},
    ("unperturbed", "hinf-nominal"): {"settling_time_s": 6.2, "peak_force_n": 3.0},
    ("perturbed", "hinf"): {"settling_time_s": 5.0, "peak_force_n": None},
    ("perturbed", "hinf-nominal"): {"settling_time_s": 7.0, "peak_force_n": None},
    ("perturbed", "pi-paper"): {"settling_time_s": None, "peak_force_n": None},
}


@dataclass
class Report:
    """Everything the report prints, as data."""

    design: dict
    runs: dict[tuple[str, str], dict]
    backlash_fit: dict
    config_source: str
    robustness: dict | None = None  # the summary of the population sweep, if one was run
    robustness_command: str = ""
    targets: dict[tuple[str, str], dict] | None = None  # strict 20 s metrics, hinf both ways
    tracking: list[dict] | None = (
        None  # reference tracking (ecp_rt.studies.tracking.tracking_table)
    )


def paper_design_model(cfg: RigConfig) -> DesignModel:
    """The paper's literal design problem: rho = 1, unit noise and disturbance levels in SI, its
    lambdas."""
    d = replace(cfg.design, rho=1.0, noise_level_m=1.0, disturbance_level_n=1.0)
    l1, l2, l3 = PAPER_LAMBDA
    return design_model(cfg.plant, d, replace(cfg.controller, lambda1=l1, lambda2=l2, lambda3=l3))


def _paper_gamma_min(cfg: RigConfig) -> float:
    return gamma_min(paper_design_model(cfg), cfg.design.epsilon, cfg.design.bisection_rel_tol)


def _backlash_fit(cfg: RigConfig, trace: Trace) -> dict:
    """RMS difference between the plant's dead-zone force and each smooth shape along a run (Fig.
    5)."""
    p = cfg.plant
    d = trace.x[:, 0] - trace.x[:, 2]
    out = {"deadzone_rms_n": float(np.sqrt(np.mean(trace.transmitted**2)))}
    for shape in ("paper", "matched"):
        h = smooth_eta_scale(p.c, shape)
        smooth = np.array([smooth_force(v, p.k, h) for v in d])
        out[f"{shape}_rms_diff_n"] = float(np.sqrt(np.mean((smooth - trace.transmitted) ** 2)))
    return out


def _executed(sweep: Sweep, jobs: int) -> SweepResult:
    """The sweep's runs, with their progress on stderr."""
    runs = sweep.runs()
    progress = Progress(len(runs))
    try:
        return execute(
            runs, jobs=jobs, on_row=lambda row: progress.advance(row["error"] is not None)
        )
    finally:
        progress.end()


def build_report(
    cfg: RigConfig,
    duration_s: float = 10.0,
    population: Sweep | None = None,
    population_command: str = "",
    jobs: int = -1,
) -> Report:
    """Run the paper's experiments (both scenarios, all controllers) and collect the comparison;
    with ``population``, also that sweep (``population_command`` is how to rerun it)."""
    des = design_from_config(cfg)
    design = {
        "gamma": des.gamma,
        "gamma_min": des.gamma_min,
        "gamma_min_unperturbed": des.gamma_min_unperturbed,
        "paper_weights_gamma_min": _paper_gamma_min(cfg),
        "coupling": des.model.coupling_choice,
        "K": des.K[0].tolist(),
    }
    paper_cfg = cfg.with_overrides(PAPER_STRUCTURE, "the paper's structure")
    paper_des = design_from_config(paper_cfg)
    hinf_both = {"hinf": (cfg, des), PAPER_HINF: (paper_cfg, paper_des)}
    runs = {}
    fit = {}
    targets = {}
    heartbeat = Heartbeat("report")
    heartbeat.beat("the paper's scenarios, every controller", force=True)
    for scenario in ("unperturbed", "perturbed"):
        for name in (*CONTROLLERS, PAPER_HINF):
            c, d = hinf_both.get(name, (cfg, des))
            controller = make_controller("hinf" if name == PAPER_HINF else name, c, d)
            trace = run_closed_loop(c, controller, SCENARIOS[scenario], duration_s)
            runs[(scenario, name)] = metrics(trace)
            if (scenario, name) == ("unperturbed", "hinf"):
                fit = _backlash_fit(cfg, trace)
            if name in hinf_both:
                strict = run_metrics(*simulate(c, controller, scenario, TARGETS_S))
                targets[(scenario, name)] = strict.as_dict()
    robustness = None
    if population is not None:
        heartbeat.beat("the population sweep (the defaults' controllers)", force=True)
        robustness = summary(population, _executed(population, jobs))
        paper_population = replace(
            population,
            nominal=population.nominal.with_overrides(PAPER_STRUCTURE, "the paper's structure"),
            controllers=("hinf",),
        )
        heartbeat.beat("the population sweep (the paper's structure)", force=True)
        paper_rows = _executed(paper_population, jobs)
        paper_summary = summary(paper_population, paper_rows)
        robustness["controllers"][PAPER_HINF] = paper_summary["controllers"]["hinf"]
        robustness["sweep"]["wall_s"] += paper_summary["sweep"]["wall_s"]
        robustness["sweep"]["finished_runs"] += paper_summary["sweep"]["finished_runs"]
        robustness["sweep"]["failed_runs"] += paper_summary["sweep"]["failed_runs"]
    heartbeat.beat("the tracking runs", force=True)
    tracking = tracking_table(cfg)
    return Report(design, runs, fit, cfg.source, robustness, population_command, targets, tracking)


def _fmt(v: float | None, unit: str, scale: float = 1.0, digits: int = 2) -> str:
    return "never" if v is None else f"{v * scale:.{digits}f} {unit}"


def to_markdown(r: Report, command: str = "ecp-rt report") -> str:
    """The report as a Markdown page; ``command`` is the command line that made it, for its
    header."""
    d = r.design
    lines = [
        "# Paper vs. simulation",
        "",
        f"Generated by `{command}` (ecp-rt {__version__}, Python "
        f"{platform.python_version()}, "
        f"config: {r.config_source}). Every number below comes from that command; rerun it after "
        "changing anything.",
        "",
        "## Design",
        "",
        "| quantity | paper | here |",
        "|---|---|---|",
        "| gamma with the paper's weights (rho = 1, D21 = I, SI units, paper's lambdas) | 0.99 "
        f"(used) | infeasible: gamma_min = {d['paper_weights_gamma_min']:.4g} |",
        f"| gamma_min, default weights (epsilon = design.epsilon) | - | {d['gamma_min']:.4g} |",
        "| gamma_min, default weights, textbook problem (epsilon = 0) | - | "
        f"{d['gamma_min_unperturbed']:.4g} |",
        f"| gamma used | 0.99 | {d['gamma']:.4g} |",
        "| coupling stiffness of the design model | not stated (tangent is degenerate) | "
        f"{d['coupling']} |",
        "",
        "## Experiments (paper's initial conditions, 10 s)",
        "",
        "Settling: first time after which |x4| stays within 0.5 mm. RMS: x4 over t >= 5 s.",
        "",
        "| scenario | controller | settling (paper) | settling (sim) | peak force (paper) | peak "
        "force (sim) | final error (sim) | RMS after 5 s (sim) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (scenario, name), m in r.runs.items():
        paper = PAPER.get((scenario, "hinf" if name == PAPER_HINF else name), {})
        p_settle = paper.get("settling_time_s")
        p_peak = paper.get("peak_force_n")
        lines.append(
            f"| {scenario} | {name} | {'-' if p_settle is None else f'~{p_settle} s'} | "
            f"{_fmt(m['settling_time_s'], 's')} | "
            f"{'-' if p_peak is None else f'~{p_peak} N'} | {_fmt(m['peak_force_n'], 'N')} | "
            f"{_fmt(m['final_error_m'], 'mm', 1e3, 3)} | {_fmt(m['rms_error_m'], 'mm', 1e3, 3)} |"
        )
    hi = r.runs[("perturbed", "hinf")]["rms_error_m"]
    pi = r.runs[("perturbed", "pi-paper")]
    pid = r.runs[("perturbed", "pid")]["rms_error_m"]

    def ratio(v: float) -> str:
        return "inf" if not hi else f"{v / hi:.2g}"

    f = r.backlash_fit
    lines += [
        "",
        "Perturbed, RMS error after 5 s against hinf: the paper's PI "
        f"**{ratio(pi['rms_error_m'])}x**, a tuned PID **{ratio(pid)}x** "
        f"({_larger_or_smaller(pid, hi)} than hinf's; paper: the "
        "H-infinity controller 'renders an outstanding performance over the PI'). With the "
        f"paper's gains the PI never moves the carts: its peak force, {pi['peak_force_n']:.3f} N, "
        "is below cart 1's Coulomb friction (plant.fc1), so that comparison says nothing; the "
        "PID is the one a lab would make.",
        "",
        *_target_lines(r),
        *_robustness_lines(r),
        *_tracking_lines(r),
        "## Transmitted force (Fig. 5)",
        "",
        "Along the unperturbed hinf run, RMS of the plant's dead-zone force and RMS difference of "
        "each smooth law at the same deflection:",
        "",
        "| dead-zone RMS | eq 5 as printed (eta = -c tanh(d/c)) | matched (eta = -(c/2) "
        "tanh(2d/c)) |",
        "|---|---|---|",
        f"| {f['deadzone_rms_n']:.3f} N | {f['paper_rms_diff_n']:.3f} N | "
        f"{f['matched_rms_diff_n']:.3f} N |",
        "",
    ]
    return "\n".join(lines)


def _larger_or_smaller(a: float | None, b: float | None) -> str:
    """How ``a`` compares with ``b`` in words (either may be missing: a run too short)."""
    if a is None or b is None:
        return "not comparable"
    return "larger" if a > b else "smaller" if a < b else "the same"


def _target_lines(r: Report) -> list[str]:
    if not r.targets:
        return []
    lines = [
        f"## Nominal targets ({TARGETS_S:g} s, strict settling)",
        "",
        "Settling: the last entry into +-0.5 mm over the whole run; margin: 0.5 mm minus the "
        "largest |x4| over the last 5 s. The defaults against the paper's structure "
        "(`PAPER_STRUCTURE` in ecp_rt/config.py: cart 1's set point at the centre of the gap, the "
        "whole initial error at once, a plain integral, the filter's friction at the configured "
        "levels, the design for 0.2 N).",
        "",
        "| scenario | controller | settling | margin at 20 s | overshoot | peak force | met |",
        "|---|---|---|---|---|---|---|",
    ]
    for (scenario, name), m in r.targets.items():
        settle = m["settling_time_s"]
        met = (
            settle is not None
            and settle <= NOMINAL_TARGETS[scenario]
            and m["band_margin_m"] >= TARGET_MARGIN_M
            and m["overshoot_m"] <= TARGET_OVERSHOOT_M
            and m["peak_force_n"] <= TARGET_PEAK_N
        )
        lines.append(
            f"| {scenario} | {name} | {_fmt(settle, 's')} | "
            f"{_fmt(m['band_margin_m'], 'mm', 1e3, 3)} | {_fmt(m['overshoot_m'], 'mm', 1e3, 2)} | "
            f"{_fmt(m['peak_force_n'], 'N')} | {'yes' if met else 'no'} |"
        )
    lines += [
        "",
        "Targets: settling <= "
        + " / ".join(f"{v:g} s ({k})" for k, v in NOMINAL_TARGETS.items())
        + f", margin >= {TARGET_MARGIN_M * 1e3:g} mm, overshoot <= {TARGET_OVERSHOOT_M * 1e3:g} "
        f"mm, peak force <= {TARGET_PEAK_N:g} N (the paper: 4.9 N).",
        "",
    ]
    return lines


def _robustness_lines(r: Report) -> list[str]:
    s = r.robustness
    if s is None:
        return []
    sw = s["sweep"]

    def q(m: dict, key: str, scale: float = 1.0, fmt: str = ".2f") -> str:
        return "never" if m[key] is None else format(m[key] * scale, fmt)

    lines = [
        f"## Robustness: {sw['rigs']} rigs, {sw['duration_s']:g} s per run",
        "",
        f"`{r.robustness_command}` ({', '.join(sw['varied'])} varied; the controllers designed "
        "on the nominal rig). Success: settled to "
        f"+-{sw['band_m'] * 1e3:g} mm within {SUCCESS_WITHIN_S:g} s and moving less than "
        f"{sw['moving_p2p_m'] * 1e3:g} mm peak-to-peak over the last 5 s. Settling: the last "
        "entry into the band over the whole run.",
        "",
        "| controller | success | never settled | stalled | still moving | settling p50 / p95 / "
        "max | overshoot p50 / p95 | peak force p95 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, c in s["controllers"].items():
        a = c["all"]
        m = a["metrics"]
        st, ov = m["settling_time_s"], m["overshoot_m"]
        rate = "-" if a["success_rate"] is None else f"{100 * a['success_rate']:.1f} %"
        lines.append(
            f"| {name} | {rate} | {a['never_settled']} | {a['stalled']} | {a['moving_at_end']} | "
            f"{q(st, 'p50')} / {q(st, 'p95')} / {q(st, 'max')} s | {q(ov, 'p50', 1e3, '.1f')} / "
            f"{q(ov, 'p95', 1e3, '.1f')} mm | {q(m['peak_force_n'], 'p95')} N |"
        )
    runs = sw["finished_runs"]
    lines += [
        "",
        f"{runs} runs, {sw['failed_runs']} failed, in {sw['wall_s']:.0f} s ({sw['where']}). "
        f"The `{PAPER_HINF}` row is the same population with `PAPER_STRUCTURE` over the nominal "
        "configuration.",
        "",
        *_comparison_lines(s["controllers"]),
    ]
    return lines


def _comparison_lines(by: dict) -> list[str]:
    """The population's verdicts, in words: H-infinity against the tuned PID (p95 settling) and
    the friction-aware filter against the friction-blind one (median settling)."""

    def settle(name: str, q: str) -> float | None:
        if name not in by:
            return None
        value = by[name]["all"]["metrics"]["settling_time_s"][q]
        return None if value is None else float(value)

    def verdict(a: str, b: str, q: str, label: str) -> str:
        va, vb = settle(a, q), settle(b, q)
        if va is None or vb is None:
            return f"- {label}: `{a}` {_fmt(va, 's')}, `{b}` {_fmt(vb, 's')}."
        better = a if va < vb else b if vb < va else None
        who = "neither (a tie)" if better is None else f"`{better}` is better"
        return f"- {label}: `{a}` {va:.2f} s, `{b}` {vb:.2f} s: {who}."

    lines = []
    if "hinf" in by and "pid" in by:
        lines.append(
            verdict("hinf", "pid", "p95", "p95 settling, H-infinity against the tuned PID")
        )
    if "hinf" in by and "hinf-nominal" in by:
        lines.append(
            verdict(
                "hinf",
                "hinf-nominal",
                "p50",
                "median settling, friction- and backlash-aware filter against the friction-blind "
                "one (the paper's claim)",
            )
        )
    return [*lines, ""] if lines else []


def _tracking_lines(r: Report) -> list[str]:
    if not r.tracking:
        return []
    lines = [
        "## Reference tracking (from rest on the set points)",
        "",
        "Cart 2 follows a reference (`ecp-rt run --reference SPEC`), simulated on the configured "
        "rig from rest on the set points, over the soft start, the reference and "
        f"{AFTER_S:g} s more. Errors are the true cart 2 position against the set point the "
        "controller regulated to, over the reference's span; the lag is the delay of the best "
        "match of cart 2's path to the reference's (cross-correlation); a step is reached when "
        f"cart 2 is within {STEP_BAND_M * 1e3:g} mm of it at the end of its dwell.",
        "",
        "| reference | controller | RMS error | max error | lag | peak force | steps reached |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in r.tracking:
        reached = row["steps_reached"]
        lines.append(
            f"| {row['reference']} (`{row['spec']}`) | {row['controller']} | "
            f"{row['rms_error_m'] * 1e3:.2f} mm | {row['max_error_m'] * 1e3:.2f} mm | "
            f"{row['lag_s'] * 1e3:.0f} ms | {row['peak_force_n']:.2f} N | "
            f"{'-' if reached is None else f'{reached[0]} of {reached[1]}'} |"
        )
    return [*lines, ""]


def to_json(r: Report) -> dict:
    """The report as JSON-ready data."""
    return {
        "design": r.design,
        "runs": [{"scenario": s, "controller": c, **m} for (s, c), m in r.runs.items()],
        "backlash_fit": r.backlash_fit,
        "config": r.config_source,
        "robustness": r.robustness,
        "targets": [
            {"scenario": s, "controller": c, **m} for (s, c), m in (r.targets or {}).items()
        ],
        "tracking": r.tracking,
    }
