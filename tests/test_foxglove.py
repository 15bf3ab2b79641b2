"""The Foxglove bridge of `ecp-rt serve`, driven by a real WebSocket client speaking the Foxglove
WebSocket protocol (subprotocol foxglove.sdk.v1, written here from the protocol's spec): the
advertised channels, services and parameters; /sample at the decimated rate; the set point set
as a parameter while running; a refused parameter that changes nothing; start and stop as
service calls; all of it checked in the experiment's MCAP log."""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import websockets

from ecp_rt.cli.service import send_request
from ecp_rt.config import load_config
from ecp_rt.errors import UsageError
from ecp_rt.log.reader import open_log
from ecp_rt.runtime.sample import Sample
from ecp_rt.service.foxglove_bridge import (
    SAMPLE_FIELDS,
    SUBPROTOCOL,
    FoxgloveBridge,
    parse_listen,
    reference_text,
    sample_message,
)
from ecp_rt.service.wire import RequestRefused
from tests.test_service import TOLERANT, wait_for_state

TOPICS = ("/sample", "/event", "/log", "/state")
LAYOUT = Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Client:
    """A Foxglove WebSocket protocol client: what the server advertises and sends, by kind."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.info: dict[str, Any] = {}
        self.channels: dict[str, dict[str, Any]] = {}  # topic -> advertised channel
        self.services: dict[str, dict[str, Any]] = {}  # name -> advertised service
        self.received: dict[str, list[tuple[float, Any]]] = defaultdict(list)  # topic -> msgs
        self.parameter_replies: dict[str, list[dict[str, Any]]] = {}
        self.service_replies: dict[int, dict[str, Any]] = {}  # call id -> reply or failure
        self.statuses: list[dict[str, Any]] = []
        self._subs: dict[int, str] = {}
        self._ids = 0

    async def read(self) -> None:
        async for frame in self.ws:
            if isinstance(frame, str):
                self._text(json.loads(frame))
            elif frame[0] == 0x01:  # message data: subscription id, receive time, payload
                sub, _t_ns = struct.unpack_from("<IQ", frame, 1)
                topic = self._subs[sub]
                payload = frame[13:]
                msg = payload if topic == "/log" else json.loads(payload)  # /log: protobuf
                self.received[topic].append((time.monotonic(), msg))
            elif frame[0] == 0x03:  # service call response: service, call, encoding, payload
                _service, call, n = struct.unpack_from("<III", frame, 1)
                assert frame[13 : 13 + n] == b"json"
                self.service_replies[call] = json.loads(frame[13 + n :])

    def _text(self, msg: dict[str, Any]) -> None:
        op = msg["op"]
        if op == "serverInfo":
            self.info = msg
        elif op == "advertise":
            self.channels.update({c["topic"]: c for c in msg["channels"]})
        elif op == "advertiseServices":
            self.services.update({s["name"]: s for s in msg["services"]})
        elif op == "parameterValues":
            self.parameter_replies[msg.get("id") or ""] = msg["parameters"]
        elif op == "serviceCallFailure":
            self.service_replies[msg["callId"]] = {"failure": msg["message"]}
        elif op == "status":
            self.statuses.append(msg)

    def _next(self) -> int:
        self._ids += 1
        return self._ids

    async def subscribe(self, *topics: str) -> None:
        subs = []
        for topic in topics:
            sub = self._next()
            self._subs[sub] = topic
            subs.append({"id": sub, "channelId": self.channels[topic]["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def get_parameters(self, *names: str) -> dict[str, Any]:
        rid = f"get-{self._next()}"
        await self.ws.send(
            json.dumps({"op": "getParameters", "parameterNames": list(names), "id": rid})
        )
        params = await until(lambda: self.parameter_replies.get(rid))
        return {p["name"]: p.get("value") for p in params}

    async def set_parameter(self, name: str, value: Any) -> dict[str, Any]:
        rid = f"set-{self._next()}"
        param: dict[str, Any] = {"name": name, "value": value}
        if isinstance(value, float):
            param["type"] = "float64"
        await self.ws.send(json.dumps({"op": "setParameters", "parameters": [param], "id": rid}))
        params = await until(lambda: self.parameter_replies.get(rid))
        return {p["name"]: p.get("value") for p in params}

    async def call(self, service: str, request: dict[str, Any] | None = None) -> dict[str, Any]:
        call = self._next()
        sid = self.services[service]["id"]
        body = json.dumps(request or {}).encode()
        frame = b"\x02" + struct.pack("<III", sid, call, 4) + b"json" + body
        await self.ws.send(frame)
        return await until(lambda: self.service_replies.get(call))

    def messages(self, topic: str) -> list[Any]:
        return [m for _, m in self.received[topic]]


async def until(get: Callable[[], Any], timeout_s: float = 20.0) -> Any:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = get()
        if value:
            return value
        await asyncio.sleep(0.02)
    raise AssertionError("timed out waiting for the server")


async def connect(
    port: int, timeout_s: float = 30.0, services: int = 4
) -> tuple[Any, Client, asyncio.Task]:
    end = time.monotonic() + timeout_s
    while True:
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL])
            break
        except OSError:
            if time.monotonic() > end:
                raise
            await asyncio.sleep(0.1)
    client = Client(ws)
    reader = asyncio.create_task(client.read())
    await until(
        lambda: client.info and len(client.channels) >= 4 and len(client.services) >= services
    )
    return ws, client, reader


def test_parse_listen_and_reference_text() -> None:
    assert parse_listen("8765") == ("127.0.0.1", 8765)
    assert parse_listen("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_listen("[::1]:9000") == ("::1", 9000)
    for bad in ("", "x", "70000", ":80", "host:"):
        with pytest.raises(UsageError, match=r"\[HOST:\]PORT"):
            parse_listen(bad)
    assert reference_text(None) == ""
    assert reference_text({"kind": "step", "size_m": 0.005, "dwell_s": 1.0, "reps": 2}) == (
        "step:size_m=0.005,dwell_s=1,reps=2"
    )


def idle_like(seq: int) -> Sample:
    nan = math.nan
    return Sample(
        1.5, 0.5, seq, (10, -20), (0.001, 0.002), (nan, nan), (nan,) * 5, nan, nan, nan, 0.0,
        12.5, 0.0, 3,
    )  # fmt: skip


def test_sample_message_names_every_field_and_sends_nan_as_null() -> None:
    msg = sample_message(idle_like(7))
    assert list(msg) == [name for name, *_ in SAMPLE_FIELDS]
    assert msg["seq"] == 7 and msg["counts2"] == -20 and msg["q2_m"] == 0.002
    assert msg["r2_m"] is None and msg["e1_m"] is None and msg["xi5"] is None
    assert msg["lateness_us"] == 12.5 and msg["status"] == 3
    json.dumps(msg, allow_nan=False)  # strict JSON: Foxglove's parser takes no NaN


class FakeService:
    """Refuses what Service refuses in these cases; records what it was asked."""

    def __init__(self) -> None:
        self.requests: list[tuple[str, dict]] = []
        self.qdo = 0.01

    def handle(self, cmd: str, args: dict[str, Any], source: str = "") -> dict[str, Any]:
        assert source == "Foxglove"  # so the log says where a stop came from
        self.requests.append((cmd, args))
        if cmd == "set" and not (-0.03 < args["value"] < 0.03):
            raise RequestRefused("bad_argument", f"setpoint.qdo={args['value']} is out of travel")
        if cmd == "stop":
            raise RequestRefused("wrong_state", "cannot stop while idle: only while running")
        if cmd == "set":
            self.qdo = args["value"]
            return {"key": args["key"], "value": args["value"], "applied": "next experiment"}
        return {"state": "armed", "experiment": 1}

    def status(self) -> dict[str, Any]:
        return {"state": "idle", "fault": None, "controller": "hinf", "reference": None,
                "experiments": 0, "log_path": None, "q_m": [0.0, math.nan]}  # fmt: skip


def run_then_close(bridge: FoxgloveBridge, scenario: Callable[[], Any]) -> None:
    """Run the async ``scenario`` against ``bridge``, then close the bridge whatever happens."""
    try:
        asyncio.run(scenario())
    finally:
        bridge.close()


def test_the_bridge_in_process_answers_parameters_and_services_and_drops_oldest() -> None:
    fake = FakeService()
    bridge = FoxgloveBridge("127.0.0.1", 0, queue_size=4, control=True)
    for seq in range(10):  # before start, and more than the queue holds: the oldest go
        bridge.sample(idle_like(seq))
    assert bridge.samples_dropped == 6 and [s.seq for s in bridge._samples] == [6, 7, 8, 9]
    bridge.start(fake, lambda: fake.qdo)

    async def scenario() -> None:
        ws, client, reader = await connect(bridge.port)
        try:
            assert ws.subprotocol == SUBPROTOCOL
            assert {"parameters", "services"} <= set(client.info["capabilities"])
            assert set(TOPICS) <= set(client.channels)
            assert client.channels["/log"]["schemaName"] == "foxglove.Log"
            assert set(client.services) == {"start", "stop", "estop", "clear"}
            await client.subscribe(*TOPICS)
            params = await client.get_parameters()
            assert params["setpoint.qdo"] == 0.01 and params["state"] == "idle"
            assert await client.set_parameter("setpoint.qdo", 0.02) == {"setpoint.qdo": 0.02}
            # refused: the reply keeps the value, a warning says why, the service changed nothing
            assert await client.set_parameter("setpoint.qdo", 5.0) == {"setpoint.qdo": 0.02}
            assert await client.set_parameter("state", "running") == {"state": "idle"}
            assert fake.qdo == 0.02
            await until(lambda: len(client.statuses) >= 2)
            assert "out of travel" in client.statuses[0]["message"]
            assert "read-only" in client.statuses[1]["message"]
            reply = await client.call("start", {"duration_s": 3})
            assert reply == {"ok": True, "result": {"state": "armed", "experiment": 1}}
            reply = await client.call("stop")
            assert reply["ok"] is False and reply["error"]["code"] == "wrong_state"
            bridge.event("setpoint", {"setpoint.qdo": 0.02, "x": math.nan})
            bridge.sample(idle_like(11))
            events = await until(lambda: client.messages("/event"))
            assert events[0]["kind"] == "setpoint" and events[0]["detail"]["x"] is None
            states = await until(lambda: client.messages("/state"))
            assert states[0]["state"] == "idle" and states[0]["q_m"] == [0.0, None]
            await until(lambda: client.messages("/log") and client.messages("/sample"))
            assert client.messages("/sample")[-1]["seq"] == 11
        finally:
            reader.cancel()
            await ws.close()

    run_then_close(bridge, scenario)
    assert ("start", {"duration_s": 3}) in fake.requests and ("stop", {}) in fake.requests


def test_the_bridge_is_view_only_unless_asked() -> None:
    """Without --foxglove-control: no services, and every parameter set refused (the Foxglove
    protocol has no authentication); the plots still come."""
    fake = FakeService()
    bridge = FoxgloveBridge("127.0.0.1", 0)
    bridge.start(fake, lambda: fake.qdo)

    async def scenario() -> None:
        ws, client, reader = await connect(bridge.port, services=0)
        try:
            assert "services" not in client.info["capabilities"] and not client.services
            assert await client.set_parameter("setpoint.qdo", 0.02) == {"setpoint.qdo": 0.01}
            await until(lambda: client.statuses)
            assert "view-only" in client.statuses[0]["message"]
            await client.subscribe("/sample")
            bridge.sample(idle_like(3))
            await until(lambda: client.messages("/sample"))
        finally:
            reader.cancel()
            await ws.close()

    run_then_close(bridge, scenario)
    assert fake.requests == [] and fake.qdo == 0.01


def read_stderr_until(proc: subprocess.Popen, text: str, timeout_s: float = 30.0) -> str:
    """What the process wrote to stderr up to and including ``text``."""
    seen, end = b"", time.monotonic() + timeout_s
    while text.encode() not in seen:
        left = end - time.monotonic()
        assert left > 0 and proc.poll() is None, seen.decode(errors="replace")
        if select.select([proc.stderr], [], [], left)[0]:
            seen += os.read(proc.stderr.fileno(), 65536)
    return seen.decode()


@pytest.fixture
def foxglove_service(tmp_path: Path) -> Iterator[tuple[Path, Path, int, Path]]:
    short = Path(tempfile.mkdtemp(dir="/tmp", prefix="ecp-"))  # AF_UNIX paths are short
    sock, port, cfg, logs = short / "ctl.sock", free_port(), tmp_path / "t.toml", tmp_path / "runs"
    cfg.write_text(TOLERANT)
    proc = subprocess.Popen(
        [sys.executable, "-m", "ecp_rt.cli.main", "serve", "--socket", str(sock), "--config",
        str(cfg), "--log-dir", str(logs), "--foxglove", str(port), "--foxglove-control",
        "--telemetry-rate", "100"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        said = read_stderr_until(proc, "ready:")
        assert f"Foxglove WebSocket on ws://127.0.0.1:{port}" in said
        wait_for_state(sock, "idle")
        yield sock, logs, port, cfg
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
        proc.stderr.close()


@pytest.mark.slow
def test_a_foxglove_client_plots_sets_the_set_point_and_stops(foxglove_service) -> None:
    sock, logs, port, cfg_path = foxglove_service
    cfg = load_config(str(cfg_path))
    step = round(cfg.rate_hz / 100.0)  # the board samples between two telemetry samples
    new = cfg.qdo + 0.005

    async def scenario() -> dict[str, Any]:
        ws, client, reader = await connect(port)
        try:
            assert ws.subprotocol == SUBPROTOCOL
            assert {"parameters", "services"} <= set(client.info["capabilities"])
            assert set(TOPICS) <= set(client.channels) and client.info["supportedEncodings"]
            sample_schema = json.loads(client.channels["/sample"]["schema"])
            assert {"q1_m", "q2_m", "r2_m", "xi5", "tau_n", "lateness_us"} <= set(
                sample_schema["properties"]
            )
            params = await client.get_parameters()
            assert params["state"] == "idle" and params["setpoint.qdo"] == pytest.approx(cfg.qdo)
            assert params["reference"] == ""
            await client.subscribe(*TOPICS)
            reply = await client.call("start", {"duration_s": 60})
            assert reply["ok"] and reply["result"]["state"] == "armed"
            await until(lambda: any(m["state"] == "running" for m in client.messages("/state")))
            await asyncio.sleep(1.0)  # past the enable
            # the decimated rate over a few seconds of wall time
            n0, t0 = len(client.received["/sample"]), time.monotonic()
            await asyncio.sleep(3.0)
            window = client.received["/sample"][n0:]
            rate = len(window) / (time.monotonic() - t0)
            assert 60.0 < rate < 140.0, rate
            seqs = [m["seq"] for _, m in window]
            steps = [b - a for a, b in itertools.pairwise(seqs)]
            assert sum(d == step for d in steps) >= 0.9 * len(steps), steps
            # the set point, online, as a parameter
            assert await client.set_parameter("setpoint.qdo", new) == {
                "setpoint.qdo": pytest.approx(new)
            }
            # out of the travel: refused, the value unchanged, a warning on /log and the status
            assert await client.set_parameter("setpoint.qdo", 5.0) == {
                "setpoint.qdo": pytest.approx(new)
            }
            await until(lambda: client.statuses)
            assert "refused" in client.statuses[0]["message"]
            assert (await client.call("clear"))["error"]["code"] == "wrong_state"
            await asyncio.sleep(2.0)  # the minimum-jerk move reaches the new set point
            last = client.messages("/sample")[-1]
            assert last["r2_m"] == pytest.approx(new, abs=1e-6)
            reply = await client.call("stop")
            assert reply["ok"], reply
            await until(lambda: client.messages("/state")[-1]["state"] == "idle")
            kinds = [m["kind"] for m in client.messages("/event")]
            assert "setpoint" in kinds and "shutdown" in kinds
            assert len(client.messages("/log")) >= len(kinds)
            return client.messages("/state")[-1]
        finally:
            reader.cancel()
            await ws.close()

    state = asyncio.run(scenario())
    result = state["last_result"]
    assert send_request(sock, "status", {}, 10.0)["result"]["last_result"] == result
    assert result["stop_kind"] == "request"
    assert state["telemetry"]["samples_dropped"] == 0
    # the experiment's log: the set point change an event (the refused one none), stopped on
    # request
    r = open_log(result["log_path"])
    assert json.loads(r.metadata()["run"]["command_line"]) == {"cmd": "start", "duration_s": 60}
    events = list(r.events())
    moves = [e for e in events if e.kind == "setpoint"]
    assert len(moves) == 1 and moves[0].detail["setpoint.qdo"] == pytest.approx(new)
    shutdown = next(e for e in events if e.kind == "shutdown")
    assert shutdown.detail["kind"] == "request" and "stop requested" in shutdown.detail["reason"]
    assert [p.name for p in logs.iterdir()] == [Path(result["log_path"]).name]
    samples = [s for s in r.samples() if not math.isnan(s.r_m[1])]
    assert samples[-1].r_m[1] == pytest.approx(new)


def test_the_layout_plots_what_the_bridge_publishes() -> None:
    layout = json.loads(LAYOUT.read_text())
    fields = {name for name, *_ in SAMPLE_FIELDS}
    paths = [
        p["value"]
        for key, config in layout["configById"].items()
        if key.startswith("Plot!")
        for p in config["paths"]
    ]
    assert paths and all(p.split(".", 1)[0] == "/sample" for p in paths)
    assert {p.split(".", 1)[1] for p in paths} <= fields
    assert {"q1_m", "r1_m", "q2_m", "r2_m", "tau_cmd_n", "tau_n", "xi1", "lateness_us"} <= {
        p.split(".", 1)[1] for p in paths
    }
    topics = {c.get("topicPath") or c.get("topicToRender") for c in layout["configById"].values()}
    assert {"/state", "/log"} <= topics

    def panels(node: Any) -> set[str]:
        if isinstance(node, str):
            return {node}
        return panels(node["first"]) | panels(node["second"])

    assert panels(layout["layout"]) == set(layout["configById"])
