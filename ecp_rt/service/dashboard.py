"""The web dashboard of ``ecp-rt serve --http``: the page, its JSON API and its live stream.

It runs in the service process (never the loop's: :mod:`ecp_rt.service.rt_side`), on a thread
of its own with an asyncio loop and aiohttp's server. It is a telemetry sink like the Foxglove
bridge: the service's main thread hands it every n-th sample, the events and the state changes,
and it only appends them to bounded queues (a full queue drops its oldest sample, counted). A pump
sends them to every open page over a WebSocket in batches, :data:`STREAM_HZ` times a second; a
page that cannot keep up loses batches (counted per page), never slows the others.

Routes (viewing needs no token; every command does, :mod:`ecp_rt.service.dashboard_access`):

- ``GET /``: the page; ``GET /static/...``: its script, style and the vendored uPlot.
- ``GET /api/status``: the service's status, the board's status bits by name.
- ``GET /api/info``: the controllers, reference kinds, formats and where the token file is.
- ``POST /api/command/<cmd>`` with a JSON object of arguments: the control socket's request
  handler (:meth:`Service.handle <ecp_rt.service.service.Service.handle>`), the same checks and
  the same refusal sentences; the reply is the socket's ``{"ok", "result" | "error"}`` (HTTP
  200 for both: a refusal is an answer; 403 without the token or from another site's page).
- ``GET /api/experiments``: every log of ``--log-dir``, newest first, with how each ended;
  ``GET /api/experiments/<name>/<format>``: the log itself (``mcap``) or its export (``csv``,
  ``parquet``, ``mat``, ``ecp``, by :func:`ecp_rt.log.export.export`);
  ``GET /api/experiments/<name>/figures/<figure>.png``: its paper-style figures (``ecp-rt plot``);
  ``GET /api/experiments/<name>/replay``: its replay's summary (``ecp-rt replay --json``) and
  ``.../replay/<figure>.png`` the replay's figures (:mod:`ecp_rt.service.dashboard_analysis`:
  ``ecp-rt plot`` and ``ecp-rt replay`` in child processes).
- ``GET /ws``: the live stream: ``{"type": "samples", "data": {field: [values]}}`` (the fields of
  :data:`~ecp_rt.service.telemetry.SAMPLE_FIELDS`, null for NaN), ``{"type": "event", ...}``,
  ``{"type": "state", "status": {...}}`` (also once a second).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from ecp_rt.errors import EcpRtError, UsageError
from ecp_rt.hal.board import Status
from ecp_rt.jsonable import jsonable
from ecp_rt.runtime.rt import lower_thread_priority
from ecp_rt.runtime.sample import Sample
from ecp_rt.service.dashboard_access import TOKEN_HEADER, AccessToken, same_origin
from ecp_rt.service.dashboard_analysis import FIGURES, ExperimentAnalyses
from ecp_rt.service.telemetry import SAMPLE_FIELDS, Controlled, sample_message
from ecp_rt.service.wire import RequestRefused

__all__ = ["COMMANDS", "STREAM_HZ", "Dashboard", "status_bit_names"]

_log = logging.getLogger(__name__)
STATIC = Path(__file__).with_name("static")
SOURCE = "the dashboard"  # where its stops and e-stops came from, in the log
COMMANDS = ("start", "stop", "estop", "clear", "set", "reference", "controller")
EXPORT_FORMATS = ("mcap", "csv", "parquet", "mat", "ecp")
STREAM_HZ = 20.0  # batches a second to each page
STATE_EVERY_S = 1.0
PAGE_QUEUE = 64  # batches a page may fall behind before it loses them
_FIELDS = [name for name, *_ in SAMPLE_FIELDS]
_CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
)


def status_bit_names(bits: int) -> list[str]:
    """The board's status bits by name; a bit this code does not know as ``unknown 0x...``."""
    names = [f.name for f in Status if bits & f and f.name]
    unknown = bits & ~sum(int(f) for f in Status)
    return names + ([f"unknown 0x{unknown:x}"] if unknown else [])


class _Page:
    """One open page's WebSocket and its bounded queue."""

    def __init__(self, ws: web.WebSocketResponse) -> None:
        self.ws = ws
        self.queue: asyncio.Queue[str] = asyncio.Queue(PAGE_QUEUE)
        self.dropped = 0

    def put(self, text: str) -> None:
        try:
            self.queue.put_nowait(text)
        except asyncio.QueueFull:
            self.dropped += 1


class Dashboard:
    """The dashboard's server: construct it, give it to the service as a telemetry sink, then
    :meth:`start` it with the service; :meth:`close` stops it.

    Args:
        host, port: where to listen (``port`` 0 picks a free one: :attr:`port`).
        token: the command token (:class:`AccessToken`); ``token_file`` is where it was written.
        log_dir: the service's experiment logs.
    """

    def __init__(
        self,
        host: str,
        port: int,
        token: AccessToken,
        log_dir: Path,
        *,
        token_file: Path | None = None,
        queue_size: int = 4096,
    ) -> None:
        self.host, self._port = host, port
        self._token, self._token_file, self._log_dir = token, token_file, log_dir
        self._samples: deque[Sample] = deque(maxlen=max(1, queue_size))
        self._other: deque[dict[str, Any]] = deque(maxlen=1024)
        self.samples_dropped = 0
        self.samples_sent = 0
        self._pages: set[_Page] = set()
        self._service: Controlled | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._experiments: dict[str, tuple[tuple[int, int], dict[str, Any]]] = {}
        self._analyses = ExperimentAnalyses(log_dir)

    # ---- the telemetry sink: any thread, only enqueue ------------------------------------------

    def sample(self, sample: Sample) -> None:
        """Queue a (decimated) sample; a full queue drops its oldest one, counted."""
        if len(self._samples) == self._samples.maxlen:
            self.samples_dropped += 1
        self._samples.append(sample)

    def event(self, kind: str, detail: dict[str, Any], t_host_s: float | None = None) -> None:
        """Queue a run event."""
        t = time.monotonic() if t_host_s is None else t_host_s
        self._other.append({"type": "event", "t_host_s": t, "kind": kind, "detail": detail})

    def state(self, status: dict[str, Any]) -> None:
        """Queue the service's status after a change of state."""
        self._other.append({"type": "state", "status": self._status_of(status)})

    # ---- life ----------------------------------------------------------------------------------

    @property
    def token(self) -> str:
        """The command token."""
        return self._token.value

    @property
    def token_file(self) -> Path | None:
        """Where the token is written for those who may move the rig."""
        return self._token_file

    def write_token(self, gid: int | None) -> None:
        """Write the token to :attr:`token_file` (mode 0640, group ``gid``)."""
        if self._token_file is not None:
            self._token.write(self._token_file, gid)

    @property
    def port(self) -> int:
        """The port it listens on."""
        return self._port

    @property
    def url(self) -> str:
        """The page's address (without the token)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self._port}/"

    def start(self, service: Controlled, timeout_s: float = 30.0) -> None:
        """Listen and serve; a :class:`UsageError` if the address cannot be bound."""
        self._service = service
        self._thread = threading.Thread(target=self._run, name="dashboard", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise UsageError(f"--http {self.host}:{self._port}: the server did not start")
        if self._error is not None:
            self._thread.join()
            raise UsageError(f"--http {self.host}:{self._port}: cannot serve: {self._error}")

    def close(self) -> None:
        """Stop serving (open pages are closed) and join the thread. Idempotent."""
        loop, stopping = self._loop, self._stopping
        if loop is not None and stopping is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop has just ended
                loop.call_soon_threadsafe(stopping.set)
        if self._thread is not None:
            self._thread.join(30)
            self._thread = None
        self._analyses.close()

    def _run(self) -> None:
        lower_thread_priority()  # the loop's process comes first
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._serve())
        except BaseException as e:  # a bind error is reported by start()
            self._error = self._error or e
            self._ready.set()
        finally:
            loop.close()

    async def _serve(self) -> None:
        self._stopping = asyncio.Event()
        runner = web.AppRunner(self._app(), access_log=None, handle_signals=False)
        await runner.setup()
        site = web.TCPSite(runner, self.host, self._port)
        try:
            await site.start()
        except OSError as e:
            self._error = e
            self._ready.set()
            await runner.cleanup()
            return
        addresses = runner.addresses  # (host, port, ...) of each bound socket
        if addresses:
            self._port = int(addresses[0][1])
        self._ready.set()
        pump = asyncio.create_task(self._pump())
        await self._stopping.wait()
        pump.cancel()
        for page in list(self._pages):
            await page.ws.close()
        await runner.cleanup()

    # ---- the app -------------------------------------------------------------------------------

    def _app(self) -> web.Application:
        app = web.Application(middlewares=[_security_headers], client_max_size=1 << 20)
        app.router.add_get("/", self._index)
        app.router.add_static("/static/", STATIC)
        app.router.add_get("/api/status", self._status)
        app.router.add_get("/api/info", self._info)
        app.router.add_post("/api/command/{cmd}", self._command)
        app.router.add_get("/api/experiments", self._experiments_list)
        app.router.add_get("/api/experiments/{name}/{fmt}", self._download)
        app.router.add_get("/api/experiments/{name}/figures/{figure}", self._figure)
        app.router.add_get("/api/experiments/{name}/replay/{figure}", self._figure)
        app.router.add_get("/ws", self._stream)
        return app

    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    def _status_of(self, status: dict[str, Any]) -> dict[str, Any]:
        bits = status.get("status_bits")
        named = status_bit_names(int(bits)) if isinstance(bits, int) else []
        telemetry = {"samples_sent": self.samples_sent, "samples_dropped": self.samples_dropped}
        out: dict[str, Any] = jsonable({**status, "status_names": named, "dashboard": telemetry})
        return out

    def _current_status(self) -> dict[str, Any]:
        service = self._service
        return self._status_of(service.status()) if service is not None else {}

    async def _status(self, request: web.Request) -> web.Response:
        return web.json_response(self._current_status())

    async def _info(self, request: web.Request) -> web.Response:
        from ecp_rt.control.registry import CONTROLLERS
        from ecp_rt.control.trajectory import KINDS

        return web.json_response(
            {
                "controllers": list(CONTROLLERS),
                "reference_kinds": list(KINDS),
                "commands": list(COMMANDS),
                "export_formats": list(EXPORT_FORMATS),
                "token_file": None if self._token_file is None else str(self._token_file),
                "stream_hz": STREAM_HZ,
            }
        )

    async def _command(self, request: web.Request) -> web.Response:
        cmd = request.match_info["cmd"]
        if not same_origin(request.headers.get("Origin"), request.host):
            return _refusal(403, "forbidden", "this request comes from another site's page")
        if not self._token.accepts(request.headers.get(TOKEN_HEADER)):
            where = f" (in {self._token_file})" if self._token_file else ""
            return _refusal(
                403, "forbidden", f"commands need the dashboard's token{where}; nothing changed"
            )
        if cmd not in COMMANDS:
            return _refusal(404, "unknown_command", f"no command {cmd!r}; one of {COMMANDS}")
        try:
            args = await request.json() if request.can_read_body else {}
        except json.JSONDecodeError as e:
            return _refusal(400, "bad_json", f"the request body is not JSON: {e}")
        if not isinstance(args, dict):
            return _refusal(400, "bad_request", "the request body must be a JSON object")
        service = self._service
        assert service is not None
        loop = asyncio.get_running_loop()
        try:  # the handler may wait up to a second for room in the command ring
            result = await loop.run_in_executor(None, service.handle, cmd, args, SOURCE)
        except RequestRefused as e:  # answered: the socket's refusal, as the socket's reply
            return _refusal(200, e.code, e.message)
        return web.json_response({"ok": True, "result": jsonable(result)})

    # ---- experiments ---------------------------------------------------------------------------

    async def _experiments_list(self, request: web.Request) -> web.Response:
        loop = asyncio.get_running_loop()
        rows = await loop.run_in_executor(None, self._list_experiments)
        return web.json_response({"experiments": rows, "log_dir": str(self._log_dir)})

    def _list_experiments(self) -> list[dict[str, Any]]:
        rows = []
        paths = sorted(self._log_dir.glob("*.mcap"), key=lambda p: p.name, reverse=True)
        for path in paths:
            try:
                st = path.stat()
            except OSError:
                continue
            key = (st.st_mtime_ns, st.st_size)
            cached = self._experiments.get(path.name)
            if cached is None or cached[0] != key:
                cached = (key, _experiment_row(path))
                self._experiments[path.name] = cached
            rows.append(cached[1])
        return rows

    async def _download(self, request: web.Request) -> web.StreamResponse:
        name, fmt = request.match_info["name"], request.match_info["fmt"]
        path = self._analyses.log_path(name)
        if path is None:
            return self._no_log(name)
        if fmt == "replay":
            return await self._analysis(path, "replay")
        if fmt not in EXPORT_FORMATS:
            return _refusal(404, "bad_format", f"no format {fmt!r}; one of {EXPORT_FORMATS}")
        stem = name.removesuffix(".mcap")
        disposition = {"Content-Disposition": f'attachment; filename="{stem}.{fmt}"'}
        if fmt == "mcap":
            return web.FileResponse(path, headers=disposition)
        loop = asyncio.get_running_loop()
        try:
            data = await loop.run_in_executor(None, _exported, path, fmt)
        except EcpRtError as e:
            return _refusal(422, "export", str(e))
        return web.Response(body=data, headers=disposition, content_type=_CONTENT_TYPES[fmt])

    def _no_log(self, name: str) -> web.Response:
        return _refusal(404, "not_found", f"no experiment log {name!r} in {self._log_dir}")

    async def _analysis(self, path: Path, kind: str) -> web.Response:
        """The replay's summary, with its figures' addresses."""
        try:
            made = await self._analyzed(path, kind)
        except EcpRtError as e:
            return _refusal(422, kind, str(e))
        base = f"/api/experiments/{path.name}/{kind}"
        figures = [f"{base}/{name}.png" for name in made.figures]
        return web.json_response({"ok": True, "result": made.summary, "figures": figures})

    async def _analyzed(self, path: Path, kind: str) -> Any:
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(
            self._analyses.executor, self._analyses.analysis, path, kind
        )

    async def _figure(self, request: web.Request) -> web.StreamResponse:
        name, figure = request.match_info["name"], request.match_info["figure"]
        resource = request.match_info.route.resource
        kind = "figures" if resource and "/figures/" in resource.canonical else "replay"
        path = self._analyses.log_path(name)
        if path is None:
            return self._no_log(name)
        if not figure.endswith(".png") or figure.removesuffix(".png") not in FIGURES:
            return _refusal(404, "bad_figure", f"no figure {figure!r}; one of {FIGURES} (.png)")
        try:
            made = await self._analyzed(path, kind)
        except EcpRtError as e:
            return _refusal(422, kind, str(e))
        return web.Response(
            body=made.figures[figure.removesuffix(".png")], content_type="image/png"
        )

    # ---- the live stream -----------------------------------------------------------------------

    async def _stream(self, request: web.Request) -> web.StreamResponse:
        if not same_origin(request.headers.get("Origin"), request.host):
            return _refusal(403, "forbidden", "this stream is for the dashboard's own page")
        ws = web.WebSocketResponse(heartbeat=20.0, max_msg_size=1 << 16)
        await ws.prepare(request)
        page = _Page(ws)
        self._pages.add(page)
        page.put(json.dumps({"type": "state", "status": self._current_status()}))
        sender = asyncio.create_task(_send_all(page))
        try:
            async for msg in ws:  # the page sends nothing; commands go over HTTP with the token
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            self._pages.discard(page)
            sender.cancel()
        return ws

    async def _pump(self) -> None:
        next_state = 0.0
        while True:
            await asyncio.sleep(1.0 / STREAM_HZ)
            messages = self._batch()
            now = time.monotonic()
            if now >= next_state:
                next_state = now + STATE_EVERY_S
                messages.append(json.dumps({"type": "state", "status": self._current_status()}))
            for page in list(self._pages):
                for text in messages:
                    page.put(text)

    def _batch(self) -> list[str]:
        """What was queued since the last batch, as messages: the samples (columns), then the
        events and states in order."""
        out: list[str] = []
        samples = self._samples
        rows = []
        while samples:
            rows.append(sample_message(samples.popleft()))
        if rows:
            self.samples_sent += len(rows)
            data = {name: [r[name] for r in rows] for name in _FIELDS}
            out.append(json.dumps({"type": "samples", "data": data}))
        other = self._other
        while other:
            out.append(json.dumps(jsonable(other.popleft()), default=str))
        return out


async def _send_all(page: _Page) -> None:
    with contextlib.suppress(ConnectionError, RuntimeError):
        while not page.ws.closed:
            await page.ws.send_str(await page.queue.get())


@web.middleware
async def _security_headers(
    request: web.Request, handler: Callable[[web.Request], Any]
) -> web.StreamResponse:
    response: web.StreamResponse = await handler(request)
    response.headers.setdefault("Content-Security-Policy", _CSP)
    response.headers.setdefault("X-Content-Type-Options", "nosniff")
    response.headers.setdefault("Referrer-Policy", "no-referrer")
    return response


def _refusal(status: int, code: str, message: str) -> web.Response:
    return web.json_response(
        {"ok": False, "error": {"code": code, "message": message}}, status=status
    )


_CONTENT_TYPES = {
    "csv": "text/csv",
    "ecp": "text/plain",
    "parquet": "application/vnd.apache.parquet",
    "mat": "application/x-matlab-data",
}


def _exported(path: Path, fmt: str) -> bytes:
    """The log at ``path`` exported to ``fmt``, as bytes."""
    from ecp_rt.log.export import export
    from ecp_rt.log.reader import open_log

    with tempfile.TemporaryDirectory(prefix="ecp-rt-export-") as tmp:
        out = Path(tmp) / f"export.{fmt}"
        export(open_log(path), fmt, out)
        return out.read_bytes()


def _experiment_row(path: Path) -> dict[str, Any]:
    """What the experiments' list shows of one log."""
    from ecp_rt.log.reader import open_log

    row: dict[str, Any] = {"name": path.name, "bytes": path.stat().st_size}
    try:
        reader = open_log(path)
    except EcpRtError as e:
        return {**row, "problem": str(e)}
    run = reader.metadata().get("run", {})
    summary = reader.summary
    ended = next((e.detail for e in reader.events() if e.kind == "shutdown"), None)
    return {
        **row,
        "started_utc": run.get("started_utc"),
        "controller": run.get("controller"),
        "request": run.get("command_line"),
        "duration_s": summary.duration_s,
        "samples": summary.samples,
        "ended": None if ended is None else ended.get("reason"),
        "truncated": summary.truncated,
    }
