"""docs/commissioning.md run as written: every command of the guide, taken from the guide's own
text, in its order, against the virtual rig over the serial link (``ecp-hil serve``), so that the
guide and the code cannot drift apart.

The commands run verbatim through ``bash`` in a fresh directory, with two substitutions a lab
makes too: the rig's device path for ``/dev/ttyACM0``, and the virtual rig's shared-machine timing
(``hil_support.RELAXED``: a board watchdog and link timeout that ride over this machine's stalls,
as in every real-time test here) given to the commands that open the board. Where the guide tells
the person at the rig to put the brass weights on cart 1 (``--added-mass-kg``), the rig is told
(``mass KG``) before that run and the weights are taken off after it. ``status --watch`` runs until
Ctrl-C: it gets SIGINT after a few seconds.

The rig is one the daemon is not told, zeroed as the guide says (cart 1 in the middle of its gap),
so the fit must find a+b = -c/2 in the zero's coordinates.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from hil_support import RELAXED, REPO, Rig

from ecp_rt.log.reader import open_log

GUIDE = REPO / "docs" / "commissioning.md"
PORT = "/dev/ttyACM0"
HIDDEN = {
    "m1": 1.18,
    "m2": 1.09,
    "sigma01": 1.7,
    "sigma02": 1.8,
    "fc1": 0.26,
    "fc2": 0.23,
    "k": 450.0,
    "c": 0.0084,
    "ab": 0.004,  # the rig's own geometry; after the mid-gap zero the fit sees -c/2
    "force_scale": 0.93,
}
WATCH_S = 3.0
SHELL_START = ("ecp-rt ", "for ", "printf ")


def guide_commands(text: str) -> list[str]:
    """The shell commands of the guide's indented code blocks, in order: one line each, a
    ``for ... done`` loop as one."""
    units: list[str] = []
    loop: list[str] | None = None
    for line in text.splitlines():
        if not line.startswith("    "):
            continue
        code = line[4:].split("  #")[0].rstrip()
        if loop is not None:
            loop.append(code)
            if code.strip() == "done":
                units.append("\n".join(loop))
                loop = None
        elif code.startswith("for "):
            loop = [code]
        elif code.startswith(SHELL_START):
            units.append(code)
    assert loop is None, "an unterminated for loop in the guide"
    return units


def test_the_guide_has_the_whole_flow():
    """The parse itself: the guide's commands, from the wiring check to the first run."""
    words = [
        u.split()[1] if u.startswith("ecp-rt") else u.split()[0]
        for u in guide_commands(GUIDE.read_text())
    ]
    assert words[:3] == ["status", "zero", "identify"]
    for needed in ("for", "design", "sim", "sweep", "printf", "run"):
        assert needed in words, needed
    assert words[-1] == "run"


def _hidden_rig(path: Path) -> Path:
    body = "\n".join(f"{k} = {v!r}" for k, v in HIDDEN.items())
    # at rest near the middle of the travel, cart 1 in the middle of its gap (d = x1 - x4 = 0)
    path.write_text(
        f"[plant]\n{body}\n[simulation]\nnoise_std_m = 2e-6\nnoise_seed = 3\n"
        "[setpoint]\nqdo = 0.0\n[initial]\nx0 = [0.0, 0.0, 0.0, 0.0, 0.0]\n"
    )
    return path


def _for_the_rig(unit: str, rig_path: str, relaxed: Path, work: Path) -> str:
    """The lab's substitutions: the device, and the virtual rig's timing for a board command."""
    if PORT not in unit:
        return unit
    unit = unit.replace(PORT, rig_path)
    if "--config" not in unit:
        return re.sub(r"(--port \S+)", rf"\1 --config {relaxed}", unit)
    overlay = work / "rig.toml"
    if "--config rig.toml" in unit and "[board]" not in overlay.read_text():
        with overlay.open("a") as f:
            f.write("\n" + RELAXED)
    return unit


def _run(unit: str, work: Path, timeout: float) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    if "--watch" in unit:
        proc = subprocess.Popen(
            ["bash", "-c", f"exec {unit}"],
            cwd=work,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            proc.wait(WATCH_S)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGINT)  # the person's Ctrl-C
        out, err = proc.communicate(timeout=30)
        return subprocess.CompletedProcess(unit, proc.returncode, out, err)
    return subprocess.run(
        ["bash", "-e", "-c", unit],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.slow
@pytest.mark.hardware_like
def test_the_guide_commissions_the_virtual_rig_as_written(tmp_path: Path) -> None:
    units = guide_commands(GUIDE.read_text())
    relaxed = tmp_path / "relaxed.toml"
    relaxed.write_text(RELAXED)
    work = tmp_path / "lab"
    work.mkdir()
    hidden = _hidden_rig(tmp_path / "hidden.toml")
    with Rig("--transport", "serial", "--config", str(hidden), "--realtime", "20") as rig:
        rig.wait_for("ready", 5)
        for unit in units:
            mass = re.search(r"--added-mass-kg (\S+)", unit)
            if mass:  # the guide: put the brass weights on cart 1
                rig.send(f"mass {mass.group(1)}")
                assert rig.wait_for("mass", 5)["added_mass_kg"] == float(mass.group(1))
            r = _run(_for_the_rig(unit, rig.path, relaxed, work), work, timeout=900.0)
            assert r.returncode == 0, (unit, r.stdout[-2000:], r.stderr[-2000:])
            if mass:  # ... and take them off again
                rig.send("mass 0")
                assert rig.wait_for("mass", 5)["added_mass_kg"] == 0.0
    overlay = tomllib.loads((work / "rig.toml").read_text())["plant"]
    for p in ("m1", "m2", "k", "force_scale"):
        assert abs(overlay[p] / HIDDEN[p] - 1) < 0.03, (p, overlay[p])
    assert abs(overlay["c"] - HIDDEN["c"]) < 2e-4
    # zeroed mid-gap: the contact edges at -ab and -ab - c are +-c/2 from the zero
    assert abs(overlay["ab"] + HIDDEN["c"] / 2) < 2e-4, overlay["ab"]
    assert len(list((work / "runs").glob("*-identify-*.mcap"))) == 6
    first = [p for p in (work / "runs").glob("*.mcap") if "-identify-" not in p.name]
    assert len(first) == 1
    reader = open_log(first[0])
    assert reader.metadata()["run"]["backend"] == "serial"
