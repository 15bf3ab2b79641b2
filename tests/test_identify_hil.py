"""Identification through the virtual rig over the serial link: `ecp-hil serve` simulates a rig the
daemon is not told (its own `--config`), `ecp-rt identify run ... --backend serial` runs every
experiment against it in real time, and `ecp-rt identify fit` finds the rig from the logs, with the
firmware, the link and its one sample of delay in the data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hil_support import Rig, ecp_rt, write_config

from ecp_rt.config import load_config
from ecp_rt.ident.logs import board_command
from ecp_rt.log.reader import open_log
from ecp_rt.log.runlog import logged_config

# The rig the virtual board simulates, chosen once within the spread around the defaults
# (m1 1.30, m2 1.00, sigma01 2.0, sigma02 1.5, fc1 0.30, fc2 0.20, k 400, c 10 mm, ab 5 mm,
# force scale 1).
HIDDEN = {
    "m1": 1.52,
    "m2": 0.82,
    "sigma01": 2.6,
    "sigma02": 1.1,
    "fc1": 0.38,
    "fc2": 0.14,
    "k": 330.0,
    "c": 0.0125,
    "ab": 0.0062,
    "force_scale": 1.12,
}
EXPERIMENTS = ("breakaway", "velocity", "chirp", "gap", "bump")
ADDED_MASS_KG = "0.5"
RT = ("--realtime", "20")  # SCHED_FIFO for the rig where permitted (as tests/test_hil.py)


def rig_file(path: Path) -> Path:
    """The virtual rig's configuration: the hidden plant, encoder noise (quantization is the
    encoder's own), and the carts placed at rest with cart 1 in the middle of its gap."""
    body = "\n".join(f"{k} = {v!r}" for k, v in HIDDEN.items())
    path.write_text(
        f"[plant]\n{body}\n[simulation]\nnoise_std_m = 2e-6\nnoise_seed = 7\n"
        "[initial]\nx0 = [0.0, 0.0, 0.0, 0.0, 0.0]\n"
    )
    return path


def run_experiment(rig: Rig, model: str, log: Path, name: str, *extra: str) -> Path:
    """``ecp-rt identify run NAME --backend serial --port <the rig> --realtime`` on the model
    configuration, logged to ``log``."""
    r = ecp_rt(
        "identify",
        "run",
        name,
        "--backend",
        "serial",
        "--port",
        rig.path,
        "--config",
        model,
        "--realtime",
        "--log",
        str(log),
        "--json",
        *extra,
        timeout=120.0,
    )
    assert r.returncode == 0, (name, r.stderr)
    assert json.loads(r.stdout)["stop_reason"] == f"request: experiment '{name}' finished"
    rig.wait_for("disable", 5)
    return log


def test_a_late_command_is_fitted_as_the_board_held_it() -> None:
    """On time a command acts from the next tick; one written late acts from the first tick after
    it was written, and one that a newer command overtakes never acts."""
    command = np.arange(1.0, 9.0)
    on_time = np.full(8, 100.0)  # us after each sample's deadline; the period is 1000 us
    assert board_command(command, on_time, 1000.0).tolist() == command.tolist()
    written = np.array([100.0, 100.0, 1500.0, 100.0, 5000.0, 4000.0, 3000.0, 100.0])
    held = board_command(command, written, 1000.0)
    assert held.tolist() == [1.0, 2.0, 2.0, 4.0, 4.0, 4.0, 4.0, 8.0]


@pytest.mark.slow
@pytest.mark.hardware_like
def test_the_fit_finds_the_virtual_rig_over_the_serial_link(tmp_path: Path) -> None:
    """The issue's targets through the link: masses, k and the force scale within 3 %, viscous
    friction within 10 %, Coulomb friction within 10 % (or 0.02 N), c and a+b within 0.2 mm; the
    fit used one sample of delay; the daemon saw only the model configuration."""
    # the daemon's model: the defaults' plant, a board watchdog that rides over a shared machine
    model = write_config(tmp_path, name="model.toml")
    hidden = str(rig_file(tmp_path / "hidden.toml"))
    logs = []
    with Rig("--transport", "serial", "--config", hidden, *RT) as rig:
        for name in EXPERIMENTS:
            logs.append(run_experiment(rig, model, tmp_path / f"{name}.mcap", name))
    # the brass weights go on cart 1: the virtual rig now simulates the heavier cart
    with Rig(
        "--transport", "serial", "--config", hidden, "--added-mass-kg", ADDED_MASS_KG, *RT
    ) as rig:
        assert rig.wait_for("ready", 5)["added_mass_kg"] == float(ADDED_MASS_KG)
        mass = ("--added-mass-kg", ADDED_MASS_KG)
        logs.append(run_experiment(rig, model, tmp_path / "chirp-mass.mcap", "chirp", *mass))
    believed = load_config(model).plant
    for log in logs:  # the daemon and its logs know the model only
        reader = open_log(log)
        assert logged_config(reader).plant == believed
        assert reader.metadata()["run"]["backend"] == "serial"
    out = tmp_path / "fitted.toml"
    r = ecp_rt("identify", "fit", *map(str, logs), "-o", str(out), "--json", timeout=600.0)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    values = d["values"]
    # the figures docs/commissioning.md quotes (shown with pytest -s)
    errors = {p: values[p] / HIDDEN[p] - 1 for p in HIDDEN if p not in ("c", "ab")}
    print("\nerrors:", ", ".join(f"{p} {e:+.2%}" for p, e in errors.items()), end="; ")
    print(", ".join(f"{p} {(values[p] - HIDDEN[p]) * 1e3:+.3f} mm" for p in ("c", "ab")), end="; ")
    print(f"fit {d['wall_s']:.0f} s, {d['evaluations']} evaluations")
    ratio = {p: abs(values[p] - HIDDEN[p]) / d["ci95"][p] for p in HIDDEN}
    print("error / 95 % half-width:", ", ".join(f"{p} {x:.2f}" for p, x in ratio.items()))
    assert d["delay_samples"] == {str(log): 1 for log in logs}
    for p in ("m1", "m2", "k", "force_scale"):
        assert abs(values[p] / HIDDEN[p] - 1) < 0.03, (p, values[p], d)
    for p in ("sigma01", "sigma02"):
        assert abs(values[p] / HIDDEN[p] - 1) < 0.10, (p, values[p], d)
    for p in ("fc1", "fc2"):
        assert abs(values[p] - HIDDEN[p]) < max(0.1 * HIDDEN[p], 0.02), (p, values[p], d)
    for p in ("c", "ab"):
        assert abs(values[p] - HIDDEN[p]) < 2e-4, (p, values[p], d)
    assert load_config(out).plant.force_scale == pytest.approx(values["force_scale"], 1e-5)
