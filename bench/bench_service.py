"""Benchmark of `ecp-rt serve`: does the control socket (or a viewer) disturb the loop?

    python bench/bench_service.py [--duration 20] [--runs 3] [--realtime] [--json]
    python bench/bench_service.py --soak 600 [--realtime]

One `ecp-rt serve --backend sim` process (logging on, the relaxed overrun policy of
bench/relaxed.toml so every overrun is counted); experiments of ``--duration`` s at 1 kHz started
over its socket, under each condition in turn, interleaved over ``--runs`` rounds:

- ``idle``: nobody talks to the service while the experiment runs;
- ``status 100 Hz``: a client sends `status` 100 times a second and reads each reply;
- ``bad clients``: every second 100 clients connect at once and each sends a request (a quarter
  of them malformed JSON, an unknown command or an oversized line), and one client sends 200
  requests a second and never reads its replies;
- ``viewer``: a Foxglove WebSocket client (``foxglove.sdk.v1``) subscribed to every channel
  (the decimated samples, events, log, state);
- ``5 dashboard streams``: five clients of the web dashboard's WebSocket stream (``--http``):
  the dashboard server's cost;
- ``5 dashboard pages``: five pages of the dashboard open in headless Chromium (Playwright;
  without Chromium, five stream clients again), each plotting: the server's and the browser's
  cost, when the browser runs on the same machine.

The service runs with ``--foxglove`` and ``--http`` throughout (as a lab would run it), so the
conditions differ only in who is connected.

Before each experiment, bench/timer_floor.c measures the machine's floor for as long at the same
rate (SCHED_FIFO with ``--realtime``). Figures are medians over the rounds: lateness p50/p99/max,
overruns, log samples dropped, and the Python threads of the loop's process at the experiment's
end (one: nothing in that interpreter can hold the GIL while the loop waits, so the lateness
beyond the floor is the loop's own work and the kernel's, not a GIL wait). Each condition is
judged against the loop-alone targets: with ``--realtime`` lateness p99 <= the floor's p99 +
30 us and overruns <= the floor's; under normal scheduling p99 <= the floor's p99 + 50 us and
overruns <= 2x the floor's (the project's other loop benchmarks' rule).

``--soak S``: one experiment of S seconds with everything at once (the viewer, `status` 10 times
a second, the bad clients), judged on the samples the log lost (target 0) and printed with the
lateness and the overruns.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from machine_floor import c_timer_floor, judge, median_floor

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from browser import have_chromium, launch

from ecp_rt.cli.service import ServiceUnreachable, send_request

RELAXED = Path(__file__).with_name("relaxed.toml").read_text()
MARGIN_US = {True: 30.0, False: 50.0}  # --realtime or not: p99 <= floor p99 + this
OVERRUNS_VS_FLOOR = {True: 1.0, False: 2.0}  # overruns <= this x the floor's
FOXGLOVE_PORT = 18765
HTTP_PORT = 18766
PAGES = 5


def request(sock: Path, cmd: str, **args: Any) -> dict[str, Any]:
    """One request and its reply."""
    return send_request(sock, cmd, args, 60.0)


@contextlib.contextmanager
def in_background(
    work: Callable[[threading.Event], None], ready: threading.Event | None = None
) -> Iterator[None]:
    """Run ``work(stop)`` on a thread while the block runs (after ``ready``, if given, is set);
    then set ``stop`` and join it."""
    stop = threading.Event()
    t = threading.Thread(target=work, args=(stop,), daemon=True)
    t.start()
    if ready is not None:
        ready.wait(10)
    try:
        yield
    finally:
        stop.set()
        t.join(30)


@contextlib.contextmanager
def status_polling(sock: Path, hz: float = 100.0) -> Iterator[dict[str, int]]:
    """A client polling `status` at ``hz`` over one connection while the block runs."""
    counts = {"replies": 0}

    def poll(stop: threading.Event) -> None:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(str(sock))
            f = s.makefile("rwb")
            next_t = time.monotonic()
            while not stop.is_set():
                f.write(b'{"v": 1, "cmd": "status"}\n')
                f.flush()
                if json.loads(f.readline()).get("ok"):
                    counts["replies"] += 1
                next_t += 1.0 / hz
                time.sleep(max(0.0, next_t - time.monotonic()))

    with in_background(poll):
        yield counts


@contextlib.contextmanager
def bad_clients(sock: Path) -> Iterator[dict[str, int]]:
    """100 clients at once, malformed and oversized requests, and a client that never reads."""
    counts = {"replies": 0, "errors": 0}
    silent = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    silent.connect(str(sock))
    silent.setblocking(False)

    def crowd(stop: threading.Event) -> None:
        while not stop.is_set():
            conns = []
            for _ in range(100):
                c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                c.connect(str(sock))
                conns.append(c)
            garbage = [b"{not json\n", b'{"v": 1, "cmd": "launch"}\n', b"x" * 70000 + b"\n"]
            for i, c in enumerate(conns):
                c.sendall(garbage[i % 3] if i % 4 == 0 else b'{"v": 1, "cmd": "status"}\n')
            for c in conns:
                c.settimeout(10)
                with contextlib.suppress(OSError, ValueError):
                    reply = json.loads(c.makefile("rb").readline())
                    counts["replies" if reply.get("ok") else "errors"] += 1
                c.close()
            with contextlib.suppress(BlockingIOError, OSError):
                silent.send(b'{"v": 1, "cmd": "status"}\n' * 200)  # never reads the replies
            stop.wait(1.0)

    with silent, in_background(crowd):
        yield counts


@contextlib.contextmanager
def viewer(sock: Path) -> Iterator[dict[str, int]]:
    """A Foxglove WebSocket client subscribed to every advertised channel, counting messages."""
    import asyncio

    import websockets

    counts = {"messages": 0}
    connected = threading.Event()

    async def view(stop: threading.Event) -> None:
        url = f"ws://127.0.0.1:{FOXGLOVE_PORT}"
        async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
            channels: list[int] = []
            while not channels:
                msg = json.loads(await ws.recv())
                if msg.get("op") == "advertise":
                    channels = [c["id"] for c in msg["channels"]]
            subs = [{"id": i, "channelId": c} for i, c in enumerate(channels)]
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            connected.set()
            while not stop.is_set():
                with contextlib.suppress(TimeoutError):
                    frame = await asyncio.wait_for(ws.recv(), 0.2)
                    counts["messages"] += isinstance(frame, bytes)

    with in_background(lambda stop: asyncio.run(view(stop)), ready=connected):
        yield counts


@contextlib.contextmanager
def dashboard_pages(sock: Path) -> Iterator[dict[str, Any]]:
    """Five dashboard pages open in headless Chromium (Playwright), each plotting the stream; the
    samples each received. Without Chromium, five WebSocket clients of the stream instead."""
    counts: dict[str, Any] = {}
    if not have_chromium():
        with stream_clients(counts):
            yield counts
        return
    from playwright.sync_api import sync_playwright

    token = (sock.parent / "dashboard.token").read_text().strip()
    with sync_playwright() as p:
        browser = launch(p)
        try:
            pages = [browser.new_page() for _ in range(PAGES)]
            for page in pages:
                page.goto(f"http://127.0.0.1:{HTTP_PORT}/?token={token}")
            for page in pages:
                page.locator("#state").filter(has_text="running").wait_for(timeout=30_000)
            yield counts
            counts["pages"] = PAGES
            counts["samples_per_page"] = [int(pg.locator("#received").inner_text()) for pg in pages]
        finally:
            browser.close()


@contextlib.contextmanager
def dashboard_streams(sock: Path) -> Iterator[dict[str, Any]]:
    """Five clients of the dashboard's WebSocket stream: the server's cost without a browser's."""
    counts: dict[str, Any] = {}
    with stream_clients(counts):
        yield counts


@contextlib.contextmanager
def stream_clients(counts: dict[str, Any]) -> Iterator[None]:
    """:data:`PAGES` WebSocket clients of the dashboard's stream, counting samples."""
    import asyncio

    import websockets

    counts["stream_clients"], counts["samples"] = PAGES, 0

    async def read_all(stop: threading.Event) -> None:
        async def one() -> None:
            async with websockets.connect(f"ws://127.0.0.1:{HTTP_PORT}/ws") as ws:
                while not stop.is_set():
                    with contextlib.suppress(TimeoutError):
                        msg = json.loads(await asyncio.wait_for(ws.recv(), 0.2))
                        if msg["type"] == "samples":
                            counts["samples"] += len(msg["data"]["t_host_s"])

        await asyncio.gather(*(one() for _ in range(PAGES)))

    with in_background(lambda stop: asyncio.run(read_all(stop))):
        yield


@contextlib.contextmanager
def nothing(sock: Path) -> Iterator[dict[str, int]]:
    """No client at all."""
    yield {}


@contextlib.contextmanager
def everything(sock: Path) -> Iterator[dict[str, Any]]:
    """The soak's load: the viewer, `status` at 10 Hz and the bad clients, all at once."""
    with (
        viewer(sock) as seen,
        status_polling(sock, hz=10.0) as polled,
        bad_clients(sock) as crowd,
    ):
        yield {"viewer": seen, "status 10 Hz": polled, "bad clients": crowd}


def experiment(
    sock: Path, seconds: float, load: Callable[[Path], contextlib.AbstractContextManager]
) -> dict[str, Any]:
    """One experiment of ``seconds`` under ``load``; the service's result for it."""
    reply = request(sock, "start", duration_s=seconds)
    assert reply["ok"], reply
    while request(sock, "status")["result"]["state"] != "running":
        time.sleep(0.02)
    with load(sock) as counts:
        # the socket's own timeout outlasts the wait
        result = send_request(sock, "wait", {"timeout_s": seconds + 30}, seconds + 60)["result"]
    last = result["last_result"]
    assert last["stop_kind"] == "duration", last
    return {**last, "client": counts}


def start_service(tmp: Path, realtime: bool) -> tuple[subprocess.Popen, Path]:
    cfg = tmp / "bench.toml"
    cfg.write_text(RELAXED)
    sock = tmp / "ctl.sock"
    cmd = [sys.executable, "-m", "ecp_rt.cli.main", "serve", "--config", str(cfg), "--socket",
    str(sock), "--log-dir", str(tmp / "runs"), "--foxglove", str(FOXGLOVE_PORT),
           "--http", str(HTTP_PORT),
           *(["--realtime"] if realtime else [])]  # fmt: skip
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 60
    while time.monotonic() < end and proc.poll() is None:
        with contextlib.suppress(ServiceUnreachable, json.JSONDecodeError, KeyError):
            if request(sock, "status")["result"]["state"] == "idle":
                return proc, sock
        time.sleep(0.1)
    proc.kill()
    raise SystemExit(f"ecp-rt serve did not come up: {proc.communicate()[1].strip()}")


CONDITIONS = {
    "idle": nothing,
    "status 100 Hz": status_polling,
    "viewer": viewer,
    "bad clients": bad_clients,
    "5 dashboard streams": dashboard_streams,
    "5 dashboard pages": dashboard_pages,
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0, help="s per experiment (default 20)")
    ap.add_argument("--runs", type=int, default=3, help="rounds of all conditions (default 3)")
    ap.add_argument("--realtime", action="store_true", help="serve --realtime, floor with FIFO")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    ap.add_argument("--soak", type=float, metavar="S", help="one experiment of S s, all loads")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="ecp-bench-", dir="/tmp"))
    proc, sock = start_service(tmp, a.realtime)
    if a.soak:
        soak(proc, sock, a.soak, a.json)
        return
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in CONDITIONS}
    floors: list[dict[str, Any] | None] = []
    try:
        for _ in range(a.runs):
            for name, load in CONDITIONS.items():
                floors.append(c_timer_floor(a.duration, a.realtime, tmp))
                runs[name].append(experiment(sock, a.duration, load))
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
    floor = median_floor(floors)
    out: dict[str, Any] = {
        "duration_s": a.duration,
        "runs": a.runs,
        "floor": floor,
        "cpus": os.cpu_count(),
    }
    for name, rs in runs.items():
        med = {k: statistics.median(r["lateness_us"][k] for r in rs) for k in ("p50", "p99", "max")}
        overruns = statistics.median(r["overruns"] for r in rs)
        dropped = max(r.get("log_dropped", 0) for r in rs)
        verdict = judge(name, med["p99"], overruns, floor, MARGIN_US[a.realtime],
                        OVERRUNS_VS_FLOOR[a.realtime])  # fmt: skip
        threads = max(r["loop_python_threads"] for r in rs)
        out[name] = {"lateness_us": med, "overruns": overruns, "log_dropped_max": dropped,
                     "loop_python_threads_max": threads, "client": rs[-1]["client"],
                     "judged": verdict}  # fmt: skip
    if a.json:
        print(json.dumps(out, indent=2))
        return
    f = floor or {}
    nan = float("nan")
    print(
        f"machine floor (bench/timer_floor.c, {a.duration:g} s at 1 kHz, medians of "
        f"{len(floors)}): p50 {f.get('p50', nan):.0f} us, p99 {f.get('p99', nan):.0f} us, "
        f"max {f.get('max', nan):.0f} us, overruns {f.get('overruns', nan):g}"
    )
    for name in runs:
        r = out[name]
        lat = r["lateness_us"]
        print(f"{name:>14}: lateness p50 {lat['p50']:.0f} us, p99 {lat['p99']:.0f} us, max "
              f"{lat['max']:.0f} us; overruns {r['overruns']:g}; log dropped {r['log_dropped_max']}"
              f"; Python threads in the loop's process {r['loop_python_threads_max']}"
              f"; client {r['client']}")  # fmt: skip
    for name in runs:
        print(out[name]["judged"]["line"])


def soak(proc: subprocess.Popen, sock: Path, seconds: float, as_json: bool) -> None:
    """One experiment of ``seconds`` with every load at once; the log's losses judged."""
    try:
        r = experiment(sock, seconds, everything)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
    dropped = r.get("log_dropped")
    out = {
        "soak_s": seconds,
        "log_written": r.get("log_written"),
        "log_dropped": dropped,
        "lateness_us": r["lateness_us"],
        "overruns": r["overruns"],
        "loop_python_threads": r["loop_python_threads"],
        "clients": r["client"],
    }
    if as_json:
        print(json.dumps(out, indent=2))
        return
    lat = r["lateness_us"]
    print(
        f"soak {seconds:g} s at 1 kHz (viewer, status 10 Hz, bad clients): log written "
        f"{out['log_written']}, dropped {dropped}; lateness p50 {lat['p50']:.0f} us, p99 "
        f"{lat['p99']:.0f} us, max {lat['max']:.0f} us; overruns {r['overruns']}; Python "
        f"threads in the loop's process {r['loop_python_threads']}; clients {r['client']}"
    )
    verdict = "MET" if dropped == 0 else "MISSED"
    print(f"judged soak: log samples dropped {dropped} vs 0 -> {verdict}")


if __name__ == "__main__":
    main()
