"""Identification on rigs the fit is not told: the figures of the commissioning targets.

For each of ``--rigs`` random rigs (seeded; m1, m2 +-30 %, sigma and Fc +-50 %, k +-30 %, c 5-20
mm, a+b 3-7 mm, force scale +-20 %, 2 um encoder noise), the experiments of `ecp-rt identify plan`
run on the sim backend with that rig as a `--sim-plant` file (the chirp twice, once with 0.5 kg
added), then `identify fit` on the logs. It prints, per parameter, the median and largest error, on
how many rigs the target holds and on how many the true value lies inside the 95 % interval, the
largest error as a fraction of its half-width, the median and largest half-width and the median and
least effective number of pieces of the intervals (G*); the logs' residual RMS; then
the rig time of the experiments and the fit's wall time (median, max); and the closed loop on the
true rig (both scenarios, 20 s, strict settling): the H-infinity controller designed from the fit
against one designed from the true parameters, and the commissioning targets of that closed loop
(settled within 2 s unperturbed, 3 s perturbed, overshoot <= 5 mm, peak force <= 5 N). It also
counts the rigs whose fit the diagnostics flag as not explained by the model.

``--effects`` draws, per rig, the physics the fit's model leaves out (docs/simulation.md): a
static/Coulomb ratio 1.2-1.5 and a Stribeck velocity 2-10 mm/s per cart, Coulomb asymmetry
+-10 %, an amplifier lag 0.5-1.5 ms, force ripple +-2 %, and the force scale 0.85-1.15. The fit
chooses its model extensions as `identify fit` does (``--extensions none``: the plain model); the
summary says which models were chosen and how the extensions' own estimates compare with the
truth. Usage:

    python bench/bench_identify.py --rigs 10 [--seed 1] [--added-mass-kg 2] [--effects]
        [--extensions auto|none|NAME[,NAME]] [--json]
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import statistics
import tempfile
from pathlib import Path

import numpy as np

from ecp_rt.cli.identify import extensions_arg
from ecp_rt.config import load_config
from ecp_rt.control.registry import make_controller
from ecp_rt.design.hinf import design_from_config
from ecp_rt.ident.experiments import EXPERIMENTS, experiment_plan
from ecp_rt.ident.fit import PARAMS, fit_logs
from ecp_rt.ident.logs import load_experiment_log
from ecp_rt.ident.starts import starting_values
from ecp_rt.runtime.run import RunOptions, run_daemon
from ecp_rt.studies.scenarios import simulate
from ecp_rt.sweep.metrics import RunMetrics, run_metrics

NOMINAL = {"m1": 1.3, "m2": 1.0, "sigma01": 2.0, "sigma02": 1.5, "fc1": 0.3, "fc2": 0.2, "k": 400.0}
SPREAD = {"m1": 0.3, "m2": 0.3, "sigma01": 0.5, "sigma02": 0.5, "fc1": 0.5, "fc2": 0.5, "k": 0.3}
ADDED_MASS_KG = 0.5
NOISE_M = 2e-6  # the encoders' white noise (before quantization)


def target_met(p: str, true: float, fitted: float) -> bool:
    """The issue's targets: 3 % (masses, k, force scale), 10 % (viscous), 10 % or 0.02 N
    (Coulomb), 0.2 mm (c, a+b)."""
    err = abs(fitted - true)
    if p in ("m1", "m2", "k", "force_scale"):
        return err <= 0.03 * true
    if p in ("sigma01", "sigma02"):
        return err <= 0.10 * true
    if p in ("fc1", "fc2"):
        return err <= max(0.10 * true, 0.02)
    return err <= 2e-4


def random_rig(rng: np.random.Generator) -> dict[str, float]:
    rig = {p: v * (1.0 + SPREAD[p] * rng.uniform(-1.0, 1.0)) for p, v in NOMINAL.items()}
    rig["c"] = float(rng.uniform(0.005, 0.020))
    rig["ab"] = float(rng.uniform(0.003, 0.007))
    rig["force_scale"] = float(1.0 + 0.2 * rng.uniform(-1.0, 1.0))
    return rig


def random_effects(rng: np.random.Generator) -> dict[str, float]:
    """The unmodelled physics of one rig (``--effects``), within the commissioning targets'
    ranges."""
    effects: dict[str, float] = {}
    for cart in ("1", "2"):
        effects[f"fs_ratio{cart}"] = float(rng.uniform(1.2, 1.5))
        effects[f"stribeck_v{cart}"] = float(rng.uniform(0.002, 0.010))
        effects[f"fc_asym{cart}"] = float(rng.uniform(-0.10, 0.10))
    effects["amp_lag_s"] = float(rng.uniform(0.5e-3, 1.5e-3))
    effects["ripple"] = float(rng.uniform(-0.02, 0.02))
    effects["ripple_phase_rad"] = float(rng.uniform(0.0, 2.0 * math.pi))
    effects["force_scale"] = float(rng.uniform(0.85, 1.15))
    return effects


CLOSED_LOOP_TARGETS = ((2.0, 3.0), 5e-3, 5.0)  # settling (unperturbed, perturbed) s, overshoot, N


def identify(
    rig: dict[str, float],
    tmp: Path,
    seed: int,
    added_mass_kg: float = ADDED_MASS_KG,
    extensions: str | tuple[str, ...] = "auto",
) -> tuple[dict, float]:
    hidden = tmp / "rig.toml"
    body = "\n".join(f"{k} = {v!r}" for k, v in rig.items())
    hidden.write_text(
        f"[plant]\n{body}\n[simulation]\nnoise_std_m = {NOISE_M!r}\nnoise_seed = {seed}\n"
    )
    runs = [(name, 0.0) for name in EXPERIMENTS] + [("chirp", added_mass_kg)]
    paths, rig_time = [], 0.0
    for i, (name, mass) in enumerate(runs):
        path = tmp / f"{i}-{name}.mcap"
        opts = RunOptions(
            mode="fast",
            duration_s=EXPERIMENTS[name].max_duration_s + 1.0,
            plan=experiment_plan(name, mass),
            sim_plant=str(hidden),
            log_path=str(path),
        )
        summary = run_daemon(opts)
        if not summary.completed:
            raise RuntimeError(f"{name}: {summary.data['stop_reason']}")
        rig_time += summary.data["board_time_s"]
        paths.append(path)
    logs = [load_experiment_log(p) for p in paths]
    result = fit_logs(logs, starting_values(logs), extensions=extensions)
    return result.as_dict(), rig_time


def closed_loop(rig: dict[str, float], believed: dict[str, float]) -> list[RunMetrics]:
    """The metrics of the true ``rig`` under the H-infinity controller designed from the
    ``believed`` plant, both scenarios."""
    base = load_config()
    true_cfg = base.with_overrides({"plant": rig}, "true rig")
    cfg = base.with_overrides({"plant": believed}, "believed rig")
    design = design_from_config(cfg)
    out = []
    for scenario in ("unperturbed", "perturbed"):
        controller = make_controller("hinf", cfg, design)
        t, x4, force = simulate(true_cfg, controller, scenario, 20.0, cfg.plant.force_scale)
        out.append(run_metrics(t, x4, force))
    return out


def closed_loop_met(metrics: list[RunMetrics]) -> bool:
    """The commissioning targets of the closed loop, both scenarios."""
    settle, overshoot, force = CLOSED_LOOP_TARGETS
    return all(
        m.settling_time_s is not None
        and m.settling_time_s <= limit
        and m.overshoot_m <= overshoot
        and m.peak_force_n <= force
        for m, limit in zip(metrics, settle, strict=True)
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rigs", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true", help="one JSON line per rig, then the summary")
    ap.add_argument(
        "--added-mass-kg",
        type=float,
        default=ADDED_MASS_KG,
        help=f"the mass on cart 1 for the second chirp (default {ADDED_MASS_KG:g} kg)",
    )
    ap.add_argument(
        "--effects",
        action="store_true",
        help="draw the physics the model leaves out on every rig (see the module docstring)",
    )
    ap.add_argument(
        "--extensions",
        type=extensions_arg,
        default="auto",
        help="the fit's model extensions, as identify fit's --extensions: auto (default), none "
        "(the plain model) or names (exactly that model, e.g. lag)",
    )
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    errors: dict[str, list[float]] = {p: [] for p in PARAMS}
    met = dict.fromkeys(PARAMS, 0)
    covered = dict.fromkeys(PARAMS, 0)
    beyond: dict[str, list[float]] = {p: [] for p in PARAMS}  # |error| / 95 % half-width
    halves: dict[str, list[float]] = {p: [] for p in PARAMS}  # 95 % half-widths, as errors
    pieces: dict[str, list[float]] = {p: [] for p in PARAMS}  # effective numbers of pieces
    residual_rms: list[float] = []  # counts, per log
    rig_times, walls = [], []
    ratios: list[float] = []
    unsettled = flagged = plain_flagged = loops_met = wide = 0
    models: collections.Counter[str] = collections.Counter()  # the model each fit chose
    extra: dict[str, list[tuple[float, float, float]]] = collections.defaultdict(list)
    for n in range(args.rigs):
        rig = random_rig(rng)
        if args.effects:
            rig.update(random_effects(rng))
        with tempfile.TemporaryDirectory() as tmp:
            fitted, rig_time = identify(rig, Path(tmp), n + 1, args.added_mass_kg, args.extensions)
        rig_times.append(rig_time)
        walls.append(fitted["wall_s"])
        for p in PARAMS:
            true, value, ci = rig[p], fitted["values"][p], fitted["ci95"][p]
            errors[p].append(abs(value - true) / (1.0 if p in ("c", "ab") else true))
            halves[p].append(ci / (1.0 if p in ("c", "ab") else true))
            pieces[p].append(fitted["effective_pieces"][p])
            met[p] += target_met(p, true, value)
            covered[p] += abs(value - true) <= ci
            beyond[p].append(abs(value - true) / ci if ci > 0 else float("inf"))
        residual_rms.extend(fitted["residual_rms_counts"].values())
        flagged += bool(fitted["diagnosis"]["mismatched"])
        wide += bool(fitted["interval_warnings"])
        tried = any(c["extensions"] for c in fitted["candidates"])  # auto: the plain was flagged
        plain_flagged += (
            tried if args.extensions == "auto" else bool(fitted["diagnosis"]["mismatched"])
        )
        models["+".join(fitted["extensions"]) or "plain"] += 1
        for p in fitted["values"]:
            if p not in PARAMS:
                extra[p].append((rig.get(p, 0.0), fitted["values"][p], fitted["ci95"][p]))
        loop = closed_loop(rig, fitted["values"])
        loops_met += closed_loop_met(loop)
        from_fit = [m.settling_time_s for m in loop]
        truth = {p: rig[p] for p in PARAMS}  # what the model can represent of the true rig
        from_truth = [m.settling_time_s for m in closed_loop(rig, truth)]
        for a, b in zip(from_fit, from_truth, strict=True):
            if a is None or b is None:
                unsettled += 1
            else:
                ratios.append(a / b)
        if args.json:
            line = {"rig": rig, "fit": fitted, "rig_time_s": rig_time, "settling_s": from_fit}
            print(json.dumps({**line, "settling_true_design_s": from_truth}), flush=True)
        else:
            print(f"rig {n + 1}/{args.rigs}: fit {fitted['wall_s']:.0f} s", flush=True)
    print(
        f"\n{args.rigs} rigs (seed {args.seed}, {args.added_mass_kg:g} kg added for the second "
        f"chirp{', with the unmodelled effects' if args.effects else ''}); error: relative, c "
        "and ab in um"
    )
    print(
        f"{'parameter':12s} {'median err':>11s} {'max err':>9s} {'target':>7s} {'in 95 %':>8s} "
        f"{'max err/CI':>10s} {'median CI':>10s} {'max CI':>9s} {'G* median':>9s} {'min':>5s}"
    )
    for p in PARAMS:
        e, h, g = np.array(errors[p]), np.array(halves[p]), np.array(pieces[p])
        unit, k = ("um", 1e6) if p in ("c", "ab") else ("%", 100.0)
        print(
            f"{p:12s} {np.median(e) * k:8.3f} {unit:2s} {e.max() * k:6.3f} {unit:2s} "
            f"{met[p]:3d}/{args.rigs} {covered[p]:4d}/{args.rigs} {max(beyond[p]):10.2f} "
            f"{np.median(h) * k:7.3f} {unit:2s} {h.max() * k:6.3f} {unit:2s} "
            f"{np.median(g):9.1f} {g.min():5.1f}"
        )
    count = 1.0 / load_config().encoder.counts_per_m
    floor = math.hypot(NOISE_M, count / math.sqrt(12.0)) / count  # noise and quantization
    print(
        f"residual RMS per log: {min(residual_rms):.3f}-{max(residual_rms):.3f} counts "
        f"(the encoder's noise and quantization alone: {floor:.3f})"
    )
    print(
        f"rig time of the experiments: median {statistics.median(rig_times):.1f} s, "
        f"max {max(rig_times):.1f} s (target <= 180 s)"
    )
    print(
        f"fit wall time: median {statistics.median(walls):.1f} s, max {max(walls):.1f} s "
        "(target <= 60 s)"
    )
    for p, rows in sorted(extra.items()):
        true, fitted_v, ci = (np.array(c) for c in zip(*rows, strict=True))
        inside = int(np.sum(np.abs(fitted_v - true) <= ci))
        error = float(np.median(np.abs(fitted_v - true)))
        print(
            f"{p:12s} fitted on {len(rows)} rigs: median |error| {error:.4g}"
            f" (truth median {np.median(true):.4g}), truth in 95 %: {inside}/{len(rows)}"
        )
    print(
        "the plain model flagged as not explaining the logs (extensions then tried): "
        f"{plain_flagged} of {args.rigs}; models chosen: "
        + ", ".join(f"{m} {n}" for m, n in models.most_common())
    )
    print(f"flagged by the diagnostics as not explained by the model: {flagged} of {args.rigs}")
    print(
        "intervals wider than the estimates (identify fit's interval warning; the truth is then "
        f"'inside' them without saying anything): {wide} of {args.rigs}"
    )
    print(
        "closed loop with the fitted overlay on the true rig, both scenarios within the targets "
        f"(settling 2 s / 3 s, overshoot 5 mm, peak force 5 N): {loops_met} of {args.rigs}"
    )
    within = sum(1 for r in ratios if abs(r - 1.0) <= 0.10)
    if ratios:
        print(
            "closed loop on the true rig, settling designed from the fit / from the truth: median "
            f"{statistics.median(ratios):.3f}, range {min(ratios):.3f}-{max(ratios):.3f}; within "
            f"10 %: {within} of {len(ratios) + unsettled} runs ({unsettled} did not settle)"
        )


if __name__ == "__main__":
    main()
