"""The web dashboard of `ecp-rt serve --http`: its access rules (a token for every command, the
Origin checked), its JSON API and live stream against a real service on the sim backend, and the
page itself in a real browser (Playwright driving Debian's chromium): samples plotted, Start,
Stop, E-stop, Clear, a refusal shown, a CSV download that parses, an experiment's figures and its
bit-exact replay. Screenshots of each view go to
build/screenshots/."""

from __future__ import annotations

import asyncio
import csv
import io
import json
import os
import socket
import stat
import time
from collections.abc import Iterator
from pathlib import Path

import aiohttp
import pytest
from browser import CHROMIUM, have_chromium, launch

from ecp_rt.config import load_config
from ecp_rt.hal.board import Status
from ecp_rt.log.reader import open_log
from ecp_rt.service.dashboard import status_bit_names
from ecp_rt.service.dashboard_access import TOKEN_HEADER, AccessToken, same_origin
from ecp_rt.service.options import parse_listen
from tests.test_service import TOLERANT, ctl, start_serve, stop_serve, wait_for_state

REQUIRED = os.environ.get("ECP_RT_REQUIRE_TARGET_TOOLS") == "1"  # .ci/run installs chromium
SCREENSHOTS = Path(__file__).resolve().parents[1] / "build" / "screenshots"


# ---- access rules (no service) -------------------------------------------------------------------


def test_the_status_bits_are_named_and_an_unknown_bit_says_so() -> None:
    assert status_bit_names(0) == []
    assert status_bit_names(int(Status.ENABLED | Status.ESTOP)) == ["ENABLED", "ESTOP"]
    assert status_bit_names(int(Status.WATCHDOG_TRIPPED) | 1 << 13) == [
        "WATCHDOG_TRIPPED",
        "unknown 0x2000",
    ]


def test_the_token_file_is_for_the_user_and_group_only(tmp_path: Path) -> None:
    token = AccessToken()
    path = tmp_path / "run" / "dashboard.token"
    token.write(path, os.getgid())
    assert path.read_text().strip() == token.value and len(token.value) >= 40
    assert stat.S_IMODE(path.stat().st_mode) == 0o640
    assert token.accepts(token.value)
    assert not token.accepts(None) and not token.accepts("") and not token.accepts("x" * 43)
    assert AccessToken().value != token.value
    token.write(path)  # replaces the old one
    assert not list(path.parent.glob(".dashboard.token.*"))


def test_only_the_dashboards_own_origin_is_accepted() -> None:
    assert same_origin(None, "127.0.0.1:8080")  # not a browser: the token decides
    assert same_origin("http://127.0.0.1:8080", "127.0.0.1:8080")
    assert not same_origin("http://evil.example", "127.0.0.1:8080")
    assert not same_origin("http://127.0.0.1:8081", "127.0.0.1:8080")
    assert not same_origin("https://127.0.0.1:8080", "127.0.0.1:8080")
    assert not same_origin("null", "127.0.0.1:8080")
    assert parse_listen("9000", "--http") == ("127.0.0.1", 9000)


# ---- the API against a real service --------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def dashboard(tmp_path: Path) -> Iterator[tuple[str, str, Path, Path]]:
    """`ecp-rt serve --http` on the sim backend: its base URL, token, socket and log dir."""
    port = _free_port()
    sock, logs, proc = start_serve(tmp_path, "--http", str(port), config=TOLERANT)
    token = (sock.parent / "dashboard.token").read_text().strip()
    try:
        yield f"http://127.0.0.1:{port}", token, sock, logs
    finally:
        assert stop_serve(proc) == 0


async def _post(base: str, cmd: str, args: dict, headers: dict) -> tuple[int, dict]:
    async with (
        aiohttp.ClientSession() as s,
        s.post(f"{base}/api/command/{cmd}", json=args, headers=headers) as r,
    ):
        return r.status, await r.json()


async def _get(base: str, path: str) -> tuple[int, bytes]:
    async with aiohttp.ClientSession() as s, s.get(f"{base}{path}") as r:
        return r.status, await r.read()


def _status(base: str) -> dict:
    code, body = asyncio.run(_get(base, "/api/status"))
    assert code == 200
    return json.loads(body)


@pytest.mark.slow
def test_commands_need_the_token_and_the_dashboards_origin(dashboard) -> None:
    base, token, _, _ = dashboard
    for headers in ({}, {TOKEN_HEADER: "wrong"}, {TOKEN_HEADER: token, "Origin": "http://x.org"}):
        code, reply = asyncio.run(_post(base, "start", {"duration_s": 1}, headers))
        assert code == 403 and reply["error"]["code"] == "forbidden", reply
    status = _status(base)
    assert status["state"] == "idle" and status["experiments"] == 0  # nothing changed

    # the stream refuses another site's page
    async def foreign_ws() -> int:
        async with aiohttp.ClientSession() as s:
            try:
                async with s.ws_connect(f"{base}/ws", headers={"Origin": "http://x.org"}):
                    return 101
            except aiohttp.WSServerHandshakeError as e:
                return e.status

    assert asyncio.run(foreign_ws()) == 403
    # with the token: the socket's own checks and refusal sentence
    cfg = load_config(None)
    far = cfg.safety.travel_max_m - cfg.qdo + 0.01
    code, reply = asyncio.run(
        _post(base, "start", {"reference": f"step:size_m={far},dwell_s=1"}, {TOKEN_HEADER: token})
    )
    assert code == 200 and reply["ok"] is False and reply["error"]["code"] == "bad_argument"
    assert "travel" in reply["error"]["message"]
    assert _status(base)["experiments"] == 0
    code, reply = asyncio.run(_post(base, "launch", {}, {TOKEN_HEADER: token}))
    assert code == 404 and reply["error"]["code"] == "unknown_command"
    # the service reads no files for its clients (it would, with its own rights)
    code, reply = asyncio.run(
        _post(base, "start", {"reference": "pwl:file=/etc/passwd"}, {TOKEN_HEADER: token})
    )
    assert reply["ok"] is False and "reads no files" in reply["error"]["message"]
    assert "root" not in reply["error"]["message"] and _status(base)["experiments"] == 0


@pytest.mark.slow
def test_the_stream_carries_samples_and_states_and_a_download_parses(dashboard) -> None:
    base, token, _, logs = dashboard

    async def stream_during_experiment() -> dict:
        got = {"samples": 0, "states": set(), "events": set()}
        async with aiohttp.ClientSession() as s, s.ws_connect(f"{base}/ws") as ws:
            code, reply = await _post(base, "start", {"duration_s": 1.5}, {TOKEN_HEADER: token})
            assert code == 200 and reply["result"]["state"] == "armed", reply
            end = time.monotonic() + 30
            while time.monotonic() < end:
                msg = json.loads((await ws.receive(timeout=10)).data)
                if msg["type"] == "samples":
                    got["samples"] += len(msg["data"]["t_host_s"])
                    assert set(msg["data"]) >= {"q1_m", "q2_m", "r2_m", "tau_n", "lateness_us"}
                elif msg["type"] == "state":
                    got["states"].add(msg["status"]["state"])
                    if "running" in got["states"] and msg["status"]["state"] == "idle":
                        break
                else:
                    got["events"].add(msg["kind"])
        return got

    got = asyncio.run(stream_during_experiment())
    assert {"armed", "running", "idle"} <= got["states"], got
    assert {"enable", "disable", "shutdown"} <= got["events"], got
    assert got["samples"] >= 100  # 100 a second, idle or running

    code, body = asyncio.run(_get(base, "/api/experiments"))
    (row,) = json.loads(body)["experiments"]
    assert row["controller"] == "hinf" and row["ended"].startswith("duration")
    code, data = asyncio.run(_get(base, f"/api/experiments/{row['name']}/csv"))
    assert code == 200
    rows = list(csv.reader(io.StringIO(data.decode())))
    assert len(rows) - 1 == row["samples"] and rows[0][0].startswith("t_host")
    code, data = asyncio.run(_get(base, f"/api/experiments/{row['name']}/mcap"))
    assert data == (logs / row["name"]).read_bytes()
    code, _ = asyncio.run(_get(base, "/api/experiments/..%2Fserve.toml/csv"))
    assert code == 404
    # its figures and its replay, as `ecp-rt plot` and `ecp-rt replay` make them
    exp = f"/api/experiments/{row['name']}"
    for figure in ("position_errors", "estimated_velocities", "control_force"):
        code, data = asyncio.run(_get(base, f"{exp}/figures/{figure}.png"))
        assert code == 200 and data.startswith(b"\x89PNG") and len(data) > 5000, figure
    code, body = asyncio.run(_get(base, f"{exp}/figures/bode.png"))
    assert code == 404 and b"bad_figure" in body
    code, body = asyncio.run(_get(base, "/api/experiments/none.mcap/figures/control_force.png"))
    assert code == 404
    code, body = asyncio.run(_get(base, f"{exp}/replay"))
    replayed = json.loads(body)
    assert code == 200 and replayed["ok"] and replayed["result"]["exact"] is True, replayed
    assert replayed["result"]["samples"] > 0 and len(replayed["figures"]) == 3
    code, data = asyncio.run(_get(base, replayed["figures"][2]))
    assert code == 200 and data.startswith(b"\x89PNG")


# ---- the page in a real browser ------------------------------------------------------------------


@pytest.fixture
def browser() -> Iterator[object]:
    if not have_chromium():
        if REQUIRED:
            pytest.fail(f"no {CHROMIUM} (apt-get install chromium): .ci/run installs it")
        pytest.skip(f"no {CHROMIUM} (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = launch(p)
        try:
            yield b
        finally:
            b.close()


def _until(condition, timeout_s: float = 30.0) -> None:
    """Poll ``condition`` from Python (the page's CSP allows no eval for wait_for_function)."""
    end = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.1)


def _shot(page, name: str) -> None:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOTS / f"{name}.png"), full_page=True)


@pytest.mark.slow
def test_the_page_plots_runs_stops_estops_and_clears_in_a_browser(
    dashboard, browser, tmp_path: Path
) -> None:
    base, token, sock, _ = dashboard
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{base}/?token={token}")
    assert "token" not in page.url  # taken off the address bar
    state = page.locator("#state")
    state.filter(has_text="idle").wait_for()
    _until(lambda: int(page.locator("#received").inner_text()) > 50)
    # a reference outside the travel: refused with the socket's sentence, nothing starts
    page.click("nav button[data-view=run]")
    cfg = load_config(None)
    far = cfg.safety.travel_max_m - cfg.qdo + 0.01
    page.fill("#reference", f"step:size_m={far:.3f},dwell_s=1")
    page.click("#start")
    page.locator("#message.error").filter(has_text="travel").wait_for()
    assert wait_for_state(sock, "idle")["experiments"] == 0
    # start, running, stop, idle
    # a CSV of points becomes a pwl reference on the page's side
    csv_file = tmp_path / "points.csv"
    csv_file.write_text("time_s,offset_m\n0,0\n1,0.004\n2,0.004\n")
    page.set_input_files("#pwl-file", str(csv_file))
    _until(lambda: '"pwl"' in page.input_value("#reference"))
    assert json.loads(page.input_value("#reference"))["points"][1] == [1, 0.004]
    page.fill("#reference", "step:size_m=0.005,dwell_s=2")
    page.fill("#duration", "30")
    page.click("#start")
    state.filter(has_text="running").wait_for(timeout=30_000)
    # the set point moved online, as `ctl set setpoint.qdo=...` does
    new = cfg.qdo + 0.003
    page.fill("#setpoint", f"{new:.4f}")
    page.click("#setpoint-apply")
    page.locator("#message").filter(has_text="online").wait_for()
    page.click("nav button[data-view=live]")
    time.sleep(2.5)
    _shot(page, "live-running")
    page.set_viewport_size({"width": 1280, "height": 720})  # a laptop; the projector is wider
    _shot(page, "live-laptop")
    page.click("nav button[data-view=run]")
    page.click("#stop")
    state.filter(has_text="idle").wait_for(timeout=30_000)
    done = wait_for_state(sock, "idle")
    assert done["last_result"]["stop_kind"] == "request"
    assert done["setpoint_qdo_m"] == pytest.approx(new)
    setpoints = [e for e in open_log(done["log_path"]).events() if e.kind == "setpoint"]
    assert [e.detail["setpoint.qdo"] for e in setpoints] == [pytest.approx(new)]
    # e-stop: fault with its reason, then clear
    page.click("#estop")
    state.filter(has_text="fault").wait_for(timeout=30_000)
    assert "e-stop requested over the dashboard" in page.locator("#fault").inner_text()
    _shot(page, "run-fault")
    page.click("#clear")
    state.filter(has_text="idle").wait_for(timeout=30_000)
    page.click("nav button[data-view=experiments]")
    page.locator("#experiments tr").first.wait_for()
    _shot(page, "experiments")
    assert page.locator("#experiments tr").count() == 1
    # the experiment's figures and its replay, drawn by the service
    page.click("#experiments button.look-figures")
    images = page.locator("#detail-figures img")
    _until(
        lambda: (
            images.count() == 3
            and all(
                images.nth(i).evaluate("img => img.complete && img.naturalWidth > 0")
                for i in range(3)
            )
        )
    )
    _shot(page, "experiment-figures")
    page.click("#experiments button.look-replay")
    page.locator("#detail-summary").filter(has_text="bit-exact").wait_for(timeout=60_000)
    _until(lambda: images.count() == 3)
    assert not errors, errors
    # the page without the token may look but not move the rig
    viewer = browser.new_page()
    viewer.goto(base + "/")
    viewer.locator("#state").filter(has_text="idle").wait_for()
    viewer.click("#estop")
    viewer.locator("#message.error").filter(has_text="token").wait_for()
    assert wait_for_state(sock, "idle")["fault"] is None


@pytest.mark.slow
def test_ctl_reads_a_pwl_file_on_its_side(dashboard, tmp_path: Path) -> None:
    """`ecp-rt ctl reference pwl:file=PATH` reads the file itself and sends the points."""
    base, _, sock, _ = dashboard
    points = tmp_path / "pts.csv"
    points.write_text("# t, x\n0,0\n0.5,0.003\n1.5,0.003\n")
    code, reply = ctl(sock, "reference", f"pwl:file={points}")
    assert code == 0 and reply["result"]["applied"] == "next experiment", reply
    assert _status(base)["reference"] == {"kind": "pwl", "points": [[0, 0], [0.5, 0.003],
                                                                    [1.5, 0.003]]}  # fmt: skip
    code, reply = ctl(sock, "reference", "pwl:file=/nonexistent.csv")
    assert code == 2 and "cannot read pwl file" in reply["stderr"]
