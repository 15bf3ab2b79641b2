"""``ecp-rt serve`` (the daemon as a service) and ``ecp-rt ctl`` (its client over the control
socket)."""

from __future__ import annotations

import argparse
import functools
import json
import logging
import signal
import socket
import sys
from pathlib import Path
from typing import Any

from ecp_rt.cli.exit_codes import EXIT_CTL_REFUSED, EXIT_CTL_TIMED_OUT
from ecp_rt.errors import EcpRtError, UsageError

CTL_TIMEOUT_S = 10.0
_log = logging.getLogger(__name__)


class ServiceUnreachable(EcpRtError):
    """The control socket cannot be reached."""


def cmd_serve(args: argparse.Namespace) -> int:
    """``ecp-rt serve``: run the service until SIGTERM or SIGINT."""
    from ecp_rt.cli.log_lines import show_log_lines
    from ecp_rt.service.options import ServiceOptions, parse_listen
    from ecp_rt.service.service import Service
    from ecp_rt.service.socket_server import ControlServer
    from ecp_rt.service.systemd import Notifier
    from ecp_rt.service.telemetry import Telemetry

    show_log_lines("ecp-rt serve")

    opts = ServiceOptions(
        backend=args.backend,
        config=args.config,
        port=args.port,
        log_dir=Path(args.log_dir),
        telemetry_hz=args.telemetry_rate,
        realtime=args.realtime,
        process_setup=functools.partial(show_log_lines, "ecp-rt serve"),
    )
    if args.foxglove_control and args.foxglove is None:
        raise UsageError("--foxglove-control needs --foxglove [HOST:]PORT")
    sinks: list[Telemetry] = []
    bridge = None
    if args.foxglove is not None:
        from ecp_rt.service.foxglove_bridge import FoxgloveBridge

        bridge = FoxgloveBridge(
            *parse_listen(args.foxglove, "--foxglove"), control=args.foxglove_control
        )
        sinks.append(bridge)
    dashboard = None
    path = Path(args.socket) if args.socket else _default_socket()
    if args.http is not None:
        from ecp_rt.service.dashboard import Dashboard
        from ecp_rt.service.dashboard_access import AccessToken

        token_file = path.with_name("dashboard.token")
        dashboard = Dashboard(
            *parse_listen(args.http, "--http"),
            AccessToken(),
            Path(args.log_dir),
            token_file=token_file,
        )
        sinks.append(dashboard)
    service = Service(opts, telemetry=sinks)
    notifier = Notifier()
    old = {sig: signal.signal(sig, service.on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    server = ControlServer(path, service.handle, group=args.socket_group)
    try:
        server.start()
        if bridge is not None:
            bridge.start(service, lambda: service.cfg.qdo)
            how = "viewers may move the rig" if bridge.control else "view-only"
            _log.info("Foxglove WebSocket on %s, %s (Foxglove: Open connection)", bridge.url, how)
        if dashboard is not None:
            dashboard.write_token(server.gid())
            dashboard.start(service)
            _log.info(
                "dashboard on %s?token=%s (commands need the token; it is also in %s)",
                dashboard.url,
                dashboard.token,
                dashboard.token_file,
            )

        def ready() -> None:
            line = f"ready: {args.backend} board, idle; control socket {server.path}"
            _log.info("%s", line)
            notifier.ready(line)

        service.serve_forever(on_ready=ready, heartbeat=notifier.heartbeat)
    finally:
        notifier.stopping()
        server.close()
        if bridge is not None:
            bridge.close()
        if dashboard is not None:
            dashboard.close()
        for sig, handler in old.items():
            signal.signal(sig, handler)
        notifier.close()
    _log.info("stopped (amplifier disabled, board closed)")
    return 0


def _default_socket() -> Path:
    from ecp_rt.service.wire import default_socket_path

    return default_socket_path()


def _value(text: str) -> Any:
    """A ``set`` value: JSON where it parses (numbers, true/false, lists), else the text."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _client_reference(text: str) -> str:
    """A reference as the service takes it: a ``pwl:file=PATH`` is read here, by the client, and
    sent as its points (the service reads no files for its clients)."""
    from ecp_rt.control.pwl_file import PWL_PREFIX, pwl_file_of, read_pwl_points

    if not text.strip().startswith(PWL_PREFIX):
        return text
    points = read_pwl_points(pwl_file_of(text))
    return json.dumps({"kind": "pwl", "points": [list(p) for p in points]})


def _request(args: argparse.Namespace) -> tuple[str, dict[str, Any]]:
    """The control request for ``ecp-rt ctl`` 's arguments."""
    what = args.what
    if what == "set":
        key, eq, value = (args.arg or "").partition("=")
        if not eq or not key:
            raise UsageError("ctl set takes KEY=VALUE, e.g. setpoint.qdo=0.02")
        return "set", {"key": key.strip(), "value": _value(value.strip())}
    if what == "reference":
        if args.arg is None:
            raise UsageError(
                "ctl reference takes SPEC (e.g. sine:amplitude_m=0.005,freq_hz=0.5) or none"
            )
        return "reference", {"spec": _client_reference(args.arg)}
    if what == "controller":
        if args.arg is None:
            raise UsageError("ctl controller takes NAME (hinf, hinf-nominal, pid, pi-paper)")
        return "controller", {"name": args.arg}
    if args.arg is not None:
        raise UsageError(f"ctl {what} takes no argument, got {args.arg!r}")
    request: dict[str, Any] = {}
    if what == "start":
        for key, value in (
            ("controller", args.controller),
            ("reference", None if args.reference is None else _client_reference(args.reference)),
            ("duration_s", args.duration),
        ):
            if value is not None:
                request[key] = value
    if what == "wait" and args.timeout is not None:
        request["timeout_s"] = args.timeout
    return what, request


def send_request(path: Path, cmd: str, request: dict[str, Any], timeout_s: float) -> dict[str, Any]:
    """One request over the control socket and its checked reply (a dict);
    :class:`ServiceUnreachable` if nothing answers, :class:`~ecp_rt.service.wire.BadReply` for an
    answer that is not a reply."""
    from ecp_rt.service.wire import parse_reply, request_line

    line = request_line(cmd, request)
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(timeout_s)
            s.connect(str(path))
            s.sendall(line)
            data = b""
            while not data.endswith(b"\n"):
                chunk = s.recv(65536)
                if not chunk:
                    break
                data += chunk
    except FileNotFoundError:
        raise ServiceUnreachable(
            f"no control socket at {path}: is `ecp-rt serve` running (and with this --socket)?"
        ) from None
    except (ConnectionRefusedError, PermissionError, TimeoutError, OSError) as e:
        raise ServiceUnreachable(f"cannot talk to the service at {path}: {e}") from None
    if not data:
        raise ServiceUnreachable(f"the service at {path} closed the connection without a reply")
    if not data.endswith(b"\n"):
        raise ServiceUnreachable(f"the service at {path} closed the connection mid-reply")
    return parse_reply(data)


def cmd_ctl(args: argparse.Namespace) -> int:
    """``ecp-rt ctl``: one request to the running service, its reply on stdout."""
    cmd, request = _request(args)
    timeout = CTL_TIMEOUT_S if cmd != "wait" else (args.timeout or 1e9) + CTL_TIMEOUT_S
    path = Path(args.socket) if args.socket else _default_socket()
    reply = send_request(path, cmd, request, timeout)
    if args.json:
        print(json.dumps(reply, indent=2, sort_keys=True, allow_nan=False, default=str))
    elif reply.get("ok"):
        for key, value in sorted((reply.get("result") or {}).items()):
            print(f"{key:<14} {json.dumps(value, default=str)}")
    if not reply.get("ok"):
        error = reply.get("error") or {}
        print(
            f"ecp-rt ctl: refused ({error.get('code', '?')}): {error.get('message', '')}",
            file=sys.stderr,
        )
        return EXIT_CTL_REFUSED
    if cmd == "wait" and (reply.get("result") or {}).get("timed_out"):
        print("ecp-rt ctl: wait timed out; the experiment goes on", file=sys.stderr)
        return EXIT_CTL_TIMED_OUT
    return 0


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Add ``serve`` and ``ctl`` to ``ecp-rt``."""
    from ecp_rt.cli.args import board_options, positive_float

    fmt = argparse.RawDescriptionHelpFormatter
    p = subparsers.add_parser(
        "serve",
        help="run the daemon as a service: owns the board, takes commands over a Unix socket",
        formatter_class=fmt,
        description="Open the board and stay up: idle (amplifier disabled, samples read), running "
        "(an experiment started with `ecp-rt ctl start`, logged to its own MCAP under --log-dir), "
        "fault (latched until `ecp-rt ctl clear`). An experiment's end never ends the service; "
        "SIGTERM or SIGINT ends it safely (zero force, amplifier disabled).",
        epilog="states: starting -> idle -> armed -> running -> idle | fault; clear: fault -> "
        "idle.\n"
        "processes: this one (socket, viewers, systemd) and a real-time one (board, loop; its "
        "pid is `ctl status`'s loop_pid), plus a log writer per experiment.\n"
        "online (while running): setpoint.qdo, the reference; between experiments: the "
        "controller and its gains; never while running: plant.*\n"
        "exit codes: 0 stopped by a signal, 2 bad configuration or a control socket another "
        "server answers on, 5 the board cannot be opened.",
    )
    board_options(p)
    p.add_argument(
        "--socket",
        metavar="PATH",
        help="control socket (default $XDG_RUNTIME_DIR/ecp-rt/ctl.sock, else /run/ecp-rt/ctl.sock)",
    )
    p.add_argument(
        "--socket-group",
        metavar="GROUP",
        help="the control socket's group (mode 0660: its members may move the rig; default: the "
        "service's own group)",
    )
    p.add_argument(
        "--realtime",
        action="store_true",
        help="real-time scheduling and memory locking for the loop's process (the service's "
        "socket and viewers run in another), as `ecp-rt run --realtime`",
    )
    p.add_argument(
        "--log-dir",
        default="runs",
        metavar="DIR",
        help="where each experiment's MCAP log goes, named by its UTC start (default runs)",
    )
    p.add_argument(
        "--foxglove",
        metavar="[HOST:]PORT",
        help="serve the Foxglove WebSocket protocol (live plots, parameters, start/stop) on PORT "
        "of 127.0.0.1, or of HOST if given (off by default)",
    )
    p.add_argument(
        "--foxglove-control",
        action="store_true",
        help="let Foxglove viewers move the rig (its parameters and start/stop/estop/clear "
        "services). WARNING: the Foxglove protocol has no authentication: anyone who reaches "
        "the port can then start the rig. Off: the bridge is view-only",
    )
    p.add_argument(
        "--http",
        metavar="[HOST:]PORT",
        help="serve the web dashboard (live plots, experiments, start/stop, e-stop) on PORT of "
        "127.0.0.1, or of HOST if given (off by default). Viewing is open; every command needs "
        "the token printed at start and written beside the control socket (dashboard.token, "
        "mode 0640)",
    )
    p.add_argument(
        "--telemetry-rate",
        type=positive_float,
        default=100.0,
        metavar="HZ",
        help="samples per second to live viewers (default 100; the MCAP log keeps all)",
    )
    p.set_defaults(func=cmd_serve)

    add_ctl_command(subparsers)


def add_ctl_command(subparsers: argparse._SubParsersAction) -> None:
    """Add ``ctl`` (alone for a ``ecp-rt ctl`` call: the client imports no numpy or scipy)."""
    from ecp_rt.service.wire import COMMANDS as SERVICE_COMMANDS

    fmt = argparse.RawDescriptionHelpFormatter
    p = subparsers.add_parser(
        "ctl",
        help="send one command to a running `ecp-rt serve`",
        formatter_class=fmt,
        description="One request over the service's control socket; prints the reply.",
        epilog="commands:\n"
        "  status                     state, fault, positions, last experiment\n"
        "  start [--controller --reference --duration]   start an experiment (idle only)\n"
        "  stop                       end the running experiment (zero force, disabled)\n"
        "  estop                      stop now and latch a fault\n"
        "  clear                      clear a latched fault (reopens a lost board)\n"
        "  set KEY=VALUE              setpoint.qdo online; other keys between experiments\n"
        "  reference SPEC|none        cart 2's reference (online while running)\n"
        "  controller NAME            the controller of the next experiment\n"
        "  wait [--timeout S]         until the running experiment ends\n"
        "exit codes: 0 done, 2 refused (the reply says why; nothing changed), 3 `wait` timed out "
        "(the experiment goes on), 5 no service.",
    )
    p.add_argument(
        "what",
        choices=SERVICE_COMMANDS,
        metavar="COMMAND",
        help=", ".join(SERVICE_COMMANDS),
    )
    p.add_argument("arg", nargs="?", metavar="ARG", help="KEY=VALUE, SPEC or NAME")
    p.add_argument("--socket", metavar="PATH", help="the service's control socket")
    p.add_argument("--controller", help="start: the controller (default: the service's)")
    p.add_argument("--reference", metavar="SPEC", help="start: cart 2's reference")
    p.add_argument("--duration", type=float, metavar="S", help="start: end after S seconds")
    p.add_argument("--timeout", type=float, metavar="S", help="wait: give up after S seconds")
    p.add_argument("--json", action="store_true", help="print the whole reply as JSON")
    p.set_defaults(func=cmd_ctl)
