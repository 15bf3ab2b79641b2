"""Live view and control of ``ecp-rt serve`` in Foxglove, over the Foxglove WebSocket protocol.

:class:`FoxgloveBridge` is a :class:`~ecp_rt.service.telemetry.Telemetry` sink that serves the
protocol with the official ``foxglove-sdk`` (subprotocol ``foxglove.sdk.v1``), bound to
127.0.0.1 unless another host is given. Its publisher thread sends:

- ``/sample``: the samples the service hands it (decimated to the telemetry rate; the MCAP log
  keeps every one), JSON with named fields (:data:`SAMPLE_FIELDS`), NaN sent as null;
- ``/event``: the run events, ``{"t_host_s", "kind", "detail": {...}}`` as in the MCAP log;
- ``/log``: the same events and the bridge's own messages (a refused change) as ``foxglove.Log``;
- ``/state``: the service's status (each change of state, and once a second).

Parameters: ``setpoint.qdo`` and ``reference`` (a spec such as ``step:size_m=0.005,dwell_s=1``,
empty for none) can be set; ``state``, ``fault``, ``controller``, ``experiments`` and
``log_path`` are read-only. Services ``start`` (JSON ``{"controller", "reference",
"duration_s"}``, each optional), ``stop``, ``estop`` and ``clear`` answer with the control
socket's reply, ``{"ok": true, "result": {...}}`` or ``{"ok": false, "error": {"code",
"message"}}``.

Threads: :meth:`sample`, :meth:`event` and :meth:`state` run on the caller's thread (the loop's,
for samples) and only append to a bounded deque (a full one drops its oldest sample and counts
it). The SDK calls the parameter and service handlers on its own threads; they only call
:meth:`Service.handle <ecp_rt.service.service.Service.handle>`, which checks a request and
queues it, and queue a message for the publisher. A refused change changes nothing: the reply
carries the unchanged value (or the error) and a warning goes to ``/log`` and the app's status.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any

import foxglove
from foxglove import Channel, MessageSchema, Parameter, Schema, Service, ServiceSchema
from foxglove.channels import LogChannel
from foxglove.messages import Log, LogLevel, Timestamp
from foxglove.websocket import (
    Capability,
    ChannelView,
    Client,
    ServerListener,
    ServiceRequest,
    StatusLevel,
)

from ecp_rt.errors import UsageError
from ecp_rt.jsonable import jsonable
from ecp_rt.log.schema import (
    EVENT_JSON_SCHEMA,
    EVENT_TOPIC,
    LOG_ERROR,
    LOG_INFO,
    LOG_TOPIC,
    LOG_WARNING,
    SAMPLE_TOPIC,
    event_log_line,
)
from ecp_rt.runtime.events import EventKind
from ecp_rt.runtime.rt import lower_thread_priority
from ecp_rt.runtime.sample import Sample
from ecp_rt.service.options import DEFAULT_HOST, parse_listen
from ecp_rt.service.telemetry import SAMPLE_FIELDS, Controlled, sample_message
from ecp_rt.service.wire import RequestRefused

STATE_TOPIC = "/state"
DEFAULT_PORT = 8765
SUBPROTOCOL = "foxglove.sdk.v1"
SOURCE = "Foxglove"  # where its stops and e-stops came from, in the log
SERVICES = ("start", "stop", "estop", "clear")
TUNABLE = ("setpoint.qdo", "reference")  # the parameters a viewer may set
READ_ONLY = ("state", "fault", "controller", "experiments", "log_path")
STATE_EVERY_S = 1.0  # /state also goes out this often (a viewer connecting late sees it)
_LEVELS = {LOG_INFO: LogLevel.Info, LOG_WARNING: LogLevel.Warning, LOG_ERROR: LogLevel.Error}

SAMPLE_JSON_SCHEMA = {
    "title": "ecp_rt.LiveSample",
    "description": "A control-loop tick of ecp-rt, decimated to the telemetry rate; SI units",
    "type": "object",
    "properties": {
        name: {"type": [kind, "null"], "description": text} for name, kind, text, _ in SAMPLE_FIELDS
    },
}
STATE_JSON_SCHEMA = {
    "title": "ecp_rt.ServiceState",
    "description": "The status of ecp-rt serve (as `ecp-rt ctl status` shows it)",
    "type": "object",
    "properties": {
        "state": {"type": "string", "enum": ["idle", "armed", "running", "fault"]},
        "fault": {"type": ["string", "null"]},
        "controller": {"type": "string"},
        "reference": {"type": ["object", "null"]},
        "experiments": {"type": "integer"},
        "log_path": {"type": ["string", "null"]},
        "last_result": {"type": ["object", "null"]},
        "telemetry": {"type": "object", "description": "samples published and dropped"},
    },
}
_START_SCHEMA = {
    "title": "ecp_rt.StartRequest",
    "type": "object",
    "properties": {
        "controller": {"type": "string", "description": "hinf, hinf-nominal, pid, pi-paper"},
        "reference": {"type": "string", "description": "cart 2's reference spec"},
        "duration_s": {"type": "number", "description": "end after this long [s]"},
    },
}
_EMPTY_SCHEMA = {"title": "ecp_rt.EmptyRequest", "type": "object", "properties": {}}
_REPLY_SCHEMA = {
    "title": "ecp_rt.Reply",
    "description": "The control socket's reply: the result, or the error that refused it",
    "type": "object",
    "properties": {
        "ok": {"type": "boolean"},
        "result": {"type": "object"},
        "error": {
            "type": "object",
            "properties": {"code": {"type": "string"}, "message": {"type": "string"}},
        },
    },
}


def reference_text(spec: dict[str, Any] | None) -> str:
    """A reference spec as ``ecp-rt ctl reference`` takes it (JSON where it is not flat)."""
    if not spec:
        return ""
    params = {k: v for k, v in spec.items() if k != "kind"}
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in params.values()):
        return f"{spec['kind']}:" + ",".join(f"{k}={v:g}" for k, v in params.items())
    return json.dumps(spec)


def _json_schema(schema: dict[str, Any]) -> MessageSchema:
    data = json.dumps(schema).encode()
    return MessageSchema(
        encoding="json", schema=Schema(name=schema["title"], encoding="jsonschema", data=data)
    )


class FoxgloveBridge:
    """The Foxglove WebSocket server of ``ecp-rt serve`` and its publisher thread.

    Construct it, give it to the :class:`Service` as a telemetry sink, then :meth:`start` it with
    the service (``port`` 0 picks a free one: see :attr:`port`); :meth:`close` stops both.
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        queue_size: int = 1024,
        poll_s: float = 0.01,
        name: str = "ecp-rt serve",
        control: bool = False,
    ) -> None:
        self.host, self._port, self._name = host, port, name
        self.control = control  # parameters and services may move the rig (--foxglove-control)
        self._samples: deque[Sample] = deque(maxlen=max(1, queue_size))
        self._other: deque[tuple[str, Any]] = deque(maxlen=max(1, queue_size))
        self._poll_s = poll_s
        self.samples_dropped = 0
        self.other_dropped = 0
        self.samples_published = 0
        self._service: Controlled | None = None
        self._setpoint: Callable[[], float] = lambda: math.nan
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()  # guards _params between the SDK's threads and ours
        self._params: dict[str, Any] = {}
        self._context = foxglove.Context()
        self._sample_ch = Channel(SAMPLE_TOPIC, schema=SAMPLE_JSON_SCHEMA, context=self._context)
        self._event_ch = Channel(EVENT_TOPIC, schema=EVENT_JSON_SCHEMA, context=self._context)
        self._state_ch = Channel(STATE_TOPIC, schema=STATE_JSON_SCHEMA, context=self._context)
        self._log_ch = LogChannel(LOG_TOPIC, context=self._context)

    # ---- the Telemetry sink: any thread, only enqueue ------------------------------------------

    def sample(self, sample: Sample) -> None:
        """Queue a (decimated) sample; a full queue drops its oldest one, counted."""
        if len(self._samples) == self._samples.maxlen:
            self.samples_dropped += 1
        self._samples.append(sample)

    def event(self, kind: str, detail: dict[str, Any], t_host_s: float | None = None) -> None:
        """Queue a run event for ``/event`` and ``/log`` (at the loop's ``t_host_s``, as in the
        MCAP log; None: now)."""
        t = time.monotonic() if t_host_s is None else t_host_s
        self._put(("event", (t, kind, detail)))

    def state(self, status: dict[str, Any]) -> None:
        """Queue the service's status for ``/state`` and the read-only parameters."""
        self._put(("state", status))

    def refresh(self) -> None:
        """Queue a ``/state`` of the service's status now (a viewer just subscribed to it)."""
        self._put(("refresh", None))

    def _put(self, item: tuple[str, Any]) -> None:
        if len(self._other) == self._other.maxlen:
            self.other_dropped += 1
        self._other.append(item)

    # ---- life --------------------------------------------------------------------------------

    def start(self, service: Controlled, setpoint_qdo: Callable[[], float]) -> None:
        """Start the server (handlers call ``service.handle``) and the publisher thread;
        ``setpoint_qdo`` reads the set point the next experiment starts from."""
        self._service, self._setpoint = service, setpoint_qdo
        self._update_params(service.status())
        reply = _json_schema(_REPLY_SCHEMA)
        services = [
            Service(
                name,
                schema=ServiceSchema(
                    name=f"ecp_rt.{name}",
                    request=_json_schema(_START_SCHEMA if name == "start" else _EMPTY_SCHEMA),
                    response=reply,
                ),
                handler=self._call,
            )
            for name in SERVICES
            if self.control
        ]
        capabilities = [Capability.Parameters] + ([Capability.Services] if self.control else [])
        try:
            self._server = foxglove.start_server(
                name=self._name,
                host=self.host,
                port=self._port,
                capabilities=capabilities,
                server_listener=_Listener(self),
                supported_encodings=["json"],
                services=services,
                context=self._context,
            )
        except RuntimeError as e:  # the SDK's FoxgloveError: cannot bind, ...
            raise UsageError(f"--foxglove {self.host}:{self._port}: cannot serve: {e}") from None
        self._thread = threading.Thread(target=self._run, name="foxglove-bridge", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        """The port the server listens on (the one picked, for port 0)."""
        return int(self._server.port) if self._server is not None else self._port

    @property
    def url(self) -> str:
        """``ws://HOST:PORT`` to open in Foxglove."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def close(self) -> None:
        """Stop the publisher thread and the server. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._server is not None:
            self._server.stop()
            self._server = None

    # ---- the SDK's threads: check and queue, nothing more --------------------------------------

    def get_parameters(self, names: Iterable[str]) -> list[Parameter]:
        """The parameters named (all for none)."""
        with self._lock:
            values = dict(self._params)
        wanted = list(names) or list(values)
        return [_parameter(n, values[n]) for n in wanted if n in values]

    def set_parameters(self, parameters: list[Parameter]) -> list[Parameter]:
        """Apply each change through ``service.handle``; the reply holds each value as it now
        is (unchanged where refused, with a warning on ``/log``)."""
        for p in parameters:
            try:
                self._set_one(p.name, p.get_value())
            except RequestRefused as e:
                self._refused(f"parameter {p.name}", e.code, e.message)
            except Exception as e:  # not the service's refusal: still an answer, not a crash
                self._refused(f"parameter {p.name}", "error", f"{type(e).__name__}: {e}")
        return self.get_parameters(p.name for p in parameters)

    def _set_one(self, name: str, value: Any) -> None:
        if not self.control:
            raise RequestRefused(
                "read_only",
                "the Foxglove bridge is view-only (its protocol has no authentication); serve "
                "with --foxglove-control to let viewers move the rig",
            )
        service = self._service
        if service is None:
            raise RequestRefused("unavailable", "the service is not up yet")
        if name == "setpoint.qdo":
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise RequestRefused("bad_argument", f"setpoint.qdo takes metres, got {value!r}")
            result = service.handle("set", {"key": name, "value": float(value)}, SOURCE)
            new: Any = float(result.get("value", value))
        elif name == "reference":
            text = "" if value is None else str(value).strip()
            service.handle("reference", {"spec": text or None}, SOURCE)
            new = text
        elif name in READ_ONLY:
            raise RequestRefused("read_only", f"{name} is read-only (the service's state)")
        else:
            raise RequestRefused(
                "unknown_key", f"no parameter {name!r}; settable: {', '.join(TUNABLE)}"
            )
        with self._lock:
            self._params[name] = new

    def _call(self, request: ServiceRequest) -> bytes:
        """A service call: the control socket's reply for the same request, as JSON."""
        reply: dict[str, Any]
        try:
            service = self._service
            if service is None:
                raise RequestRefused("unavailable", "the service is not up yet")
            text = request.payload.decode("utf-8").strip() if request.payload else ""
            try:
                args = json.loads(text) if text else {}
            except json.JSONDecodeError as e:
                raise RequestRefused("bad_request", f"the request is not JSON: {e}") from None
            if not isinstance(args, dict):
                raise RequestRefused("bad_request", "the request must be a JSON object")
            if request.service_name != "start":
                args = {}
            result = service.handle(request.service_name, args, SOURCE)
            reply = {"ok": True, "result": result if isinstance(result, dict) else {}}
        except RequestRefused as e:
            self._refused(f"service {request.service_name}", e.code, e.message)
            reply = {"ok": False, "error": {"code": e.code, "message": e.message}}
        return json.dumps(jsonable(reply), default=str).encode()

    def _refused(self, what: str, code: str, message: str) -> None:
        self._put((EventKind.REFUSED, f"{what} refused ({code}): {message}"))

    # ---- the publisher thread ------------------------------------------------------------------

    def _run(self) -> None:
        lower_thread_priority()  # the loop's process comes first
        next_state = 0.0
        while not self._stop.wait(self._poll_s):
            self._drain()
            now = time.monotonic()
            if now >= next_state and self._service is not None:
                next_state = now + STATE_EVERY_S
                self._publish_state(self._service.status())

    def _drain(self) -> None:
        samples, other = self._samples, self._other
        live = self._sample_ch.has_sinks()  # once per drain
        while samples:
            s = samples.popleft()
            if live:
                self._sample_ch.log(sample_message(s))
                self.samples_published += 1
        while other:
            what, item = other.popleft()
            if what == "event":
                self._publish_event(*item)
            elif what == "state":
                self._publish_state(item)
            elif what == "refresh":
                if self._service is not None:
                    self._publish_state(self._service.status())
            else:
                self._log(LOG_WARNING, str(item))
                if self._server is not None:
                    self._server.publish_status(str(item), StatusLevel.Warning)

    def _publish_event(self, t_host_s: float, kind: str, detail: dict[str, Any]) -> None:
        detail = jsonable(detail)
        self._event_ch.log({"t_host_s": t_host_s, "kind": kind, "detail": detail})
        self._log(*event_log_line(kind, json.dumps(detail, default=str, sort_keys=True)))

    def _publish_state(self, status: dict[str, Any]) -> None:
        telemetry = {
            "samples_published": self.samples_published,
            "samples_dropped": self.samples_dropped,
            "messages_dropped": self.other_dropped,
        }
        self._state_ch.log(jsonable({**status, "telemetry": telemetry}))
        changes = self._update_params(status)
        if changes and self._server is not None:
            self._server.publish_parameter_values(changes)

    def _update_params(self, status: dict[str, Any]) -> list[Parameter]:
        """Take the read-only parameters from the status, and between experiments the set point
        and reference the next one starts from (an online change lasts one experiment); the
        changed ones, to publish."""
        values: dict[str, Any] = {
            "state": str(status.get("state", "")),
            "fault": str(status.get("fault") or ""),
            "controller": str(status.get("controller", "")),
            "experiments": int(status.get("experiments", 0)),
            "log_path": str(status.get("log_path") or ""),
        }
        if values["state"] not in ("armed", "running"):
            values["reference"] = reference_text(status.get("reference"))
            values["setpoint.qdo"] = float(self._setpoint())
        with self._lock:
            changed = {k: v for k, v in values.items() if self._params.get(k) != v}
            self._params.update(changed)
        return [_parameter(k, v) for k, v in changed.items()]

    def _log(self, level: int, message: str) -> None:
        self._log_ch.log(
            Log(
                timestamp=Timestamp.from_epoch_secs(time.time()),
                level=_LEVELS.get(level, LogLevel.Info),
                message=message,
                name="ecp-rt",
            )
        )


def _parameter(name: str, value: Any) -> Parameter:
    return Parameter(name, value=value)


class _Listener(ServerListener):
    """The SDK's callbacks (its threads): parameters through the bridge, nothing else."""

    def __init__(self, bridge: FoxgloveBridge) -> None:
        self._bridge = bridge

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        """A viewer subscribed: ``/state`` goes out at once rather than within a second."""
        if channel.topic == STATE_TOPIC:
            self._bridge.refresh()

    def on_get_parameters(
        self, client: Client, param_names: list[str], request_id: str | None = None
    ) -> list[Parameter]:
        """The parameters named (all for none)."""
        return self._bridge.get_parameters(param_names)

    def on_set_parameters(
        self, client: Client, parameters: list[Parameter], request_id: str | None = None
    ) -> list[Parameter]:
        """Set through the service; refused ones keep their value."""
        return self._bridge.set_parameters(parameters)


__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "SAMPLE_FIELDS",
    "SAMPLE_JSON_SCHEMA",
    "SERVICES",
    "STATE_TOPIC",
    "SUBPROTOCOL",
    "FoxgloveBridge",
    "parse_listen",
    "reference_text",
    "sample_message",
]
