"""``ecp-rt serve``: the daemon as a long-running service that owns the board link.

States (as ros2_control's lifecycle): ``starting`` (until the board is open and its samples
come), ``idle`` (link up, amplifier disabled, samples read and
shown by ``status``), ``armed`` (a start was accepted: the experiment's controller and log are
being built), ``running`` (the control loop runs an experiment: a controller, a reference, a log),
``fault`` (a safety stop, a lost link, an e-stop or a real-time process that died; latched until
``clear``). An experiment's end, whatever its reason, returns to ``idle`` or ``fault``: it never
ends the service. Each experiment logs to its own MCAP file, named by its UTC start time, never
overwriting, with the request that started it.

Processes: the board, the controller and the loop live in a real-time process of their own
(:mod:`ecp_rt.service.rt_side`, each experiment's log writer in a process of its own again);
this one, the service process, holds the control socket, the live viewers and the systemd
notifications, and shares no interpreter with the loop. Requests are checked here
(:meth:`Service.handle`, on the socket's and the viewers' threads) and sent over the command ring;
what the real-time process reports (its state, the positions, the live samples and events) comes
back over the report ring, read by the main thread (:meth:`Service.serve_forever`). Nothing on
the request path waits on the loop.

What may change when (as QUARC's tunable online / offline / not tunable): the set point and the
reference online (while running); the controller and its gains between experiments; the plant
model never while running.
"""

from __future__ import annotations

import logging
import math
import queue
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

from ecp_rt.config import SCHEMA, RigConfig, load_config
from ecp_rt.control.pwl_file import PWL_PREFIX
from ecp_rt.control.registry import CONTROLLERS
from ecp_rt.control.trajectory import Trajectory, check_reference, move, parse_reference
from ecp_rt.errors import EcpRtError, LogError
from ecp_rt.runtime.commands import Apply, MoveReference, SetReference
from ecp_rt.runtime.events import EventKind
from ecp_rt.runtime.ring import RingError
from ecp_rt.runtime.ring_log import RingEvent
from ecp_rt.runtime.sample import Sample
from ecp_rt.runtime.stop import StopFlag
from ecp_rt.service.options import ServiceOptions, check_log_dir
from ecp_rt.service.rt_process import RealtimeProcess, Report
from ecp_rt.service.rt_side import FAULT, IDLE, RUNNING
from ecp_rt.service.socket_server import Reply
from ecp_rt.service.telemetry import Telemetry
from ecp_rt.service.wire import COMMANDS, RequestRefused

__all__ = [
    "ARMED",
    "FAULT",
    "IDLE",
    "RUNNING",
    "STARTING",
    "Service",
    "ServiceOptions",
    "check_log_dir",
]

STARTING, ARMED = "starting", "armed"
_log = logging.getLogger(__name__)

# Keys ``set`` changes: online ones while running; offline ones only between experiments.
ONLINE_KEYS = ("setpoint.qdo",)
OFFLINE_SECTIONS = ("controller", "pid", "pi", "design", "loop", "safety", "setpoint")
NEVER_WHILE_RUNNING = ("plant",)
REPORT_POLL_S = 0.01  # the main thread reads the real-time process's reports this often
SILENT_S = 5.0  # a real-time process that reads no commands this long gets no watchdog beats
ESTOP_SILENT_S = 1.0  # an e-stop kills a real-time process that has read no command this long


class Service:
    """The service's state, its main loop (:meth:`serve_forever`) and the request handler."""

    def __init__(
        self,
        options: ServiceOptions,
        stop: StopFlag | None = None,
        telemetry: Sequence[Telemetry] = (),
    ) -> None:
        self.options = options
        self._sinks = tuple(telemetry)
        self.cfg: RigConfig = load_config(options.config)
        check_log_dir(options.log_dir)  # at start-up, not when the first experiment dies
        self.controller_name = "hinf"
        self.reference: Trajectory | None = None
        self.state = STARTING
        self.fault: str | None = None
        self.last_result: dict[str, Any] | None = None
        self.experiments = 0
        self.log_path: str | None = None
        self.snapshot: dict[str, Any] = {}
        self.stop_service = stop if stop is not None else StopFlag()
        self._main: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._rt: RealtimeProcess | None = None
        self._running_cfg = self.cfg  # the configuration of the experiment running
        self._started = time.monotonic()
        self._lock = threading.Lock()  # guards state changes between the threads

    # ---- the main thread -----------------------------------------------------------------------

    def serve_forever(
        self,
        on_ready: Callable[[], None] | None = None,
        heartbeat: Callable[[], None] | None = None,
    ) -> None:
        """Start the real-time process (it opens the board; its error is raised), then pass on
        what it reports and supervise it until the service is stopped (SIGTERM, SIGINT); the
        real-time process is ended safely on every way out. ``heartbeat`` (the systemd watchdog)
        is called while the real-time process reads its commands: it stops when that hangs."""
        try:
            self._start_realtime()
            self._set_state(IDLE, None)
            if on_ready is not None:
                on_ready()
            while self.stop_service.value is None:
                self._drain_main()
                self._take_reports()
                if heartbeat is not None and self._responsive():
                    heartbeat()
                time.sleep(REPORT_POLL_S)
        finally:
            rt, self._rt = self._rt, None
            if rt is not None:
                reason = self.stop_service.reason()
                rt.stop(reason.signum if reason and reason.signum else signal.SIGTERM)

    def _start_realtime(self) -> None:
        """Start the real-time process (the main thread's job); the service's snapshot gets the
        board it opened."""
        rt = RealtimeProcess(self.options, self._on_report)
        self._rt = rt
        self.snapshot = dict(rt.ready.args)
        _log.info(
            "real-time process %s: %s board open", self.snapshot["loop_pid"], rt.ready.args["board"]
        )

    def _drain_main(self) -> None:
        while True:
            try:
                job = self._main.get_nowait()
            except queue.Empty:
                return
            job()

    def _take_reports(self) -> None:
        rt = self._rt
        if rt is None:
            return
        alive = rt.alive()  # before the read: a process that has ended has said all it will
        try:
            for item in rt.reports():
                self._on_report(item)
        except RingError as e:  # fail closed: a process that says what we cannot read is ended
            self._lose_realtime(
                rt, f"the real-time process sent what this service cannot read ({e})"
            )
            return
        if not alive:
            self._lose_realtime(rt, None)

    def _lose_realtime(self, rt: RealtimeProcess, why: str | None) -> None:
        """End ``rt`` (it is joined, its rings removed) and latch the fault: ``why``, or that it
        ended unasked. The first reason stays latched (an e-stop that killed it)."""
        self._rt = None
        rt.stop(signal.SIGTERM)
        why = why or (
            f"the real-time process ended unasked (exit code {rt.exitcode}); the board was "
            "closed by it, or disabled by its watchdog; clear starts it again"
        )
        if self.state == FAULT:
            _log.error("%s", why)
        else:
            self._latch(why)

    def _responsive(self) -> bool:
        """True unless the real-time process runs but has read no command for :data:`SILENT_S`
        (hung); a service whose real-time process died is responsive (it shows the fault)."""
        rt = self._rt
        return rt is None or rt.silent_s() < SILENT_S

    def _on_report(self, item: Report) -> None:
        """One report of the real-time process: to the live viewers, or into the service's
        state."""
        if isinstance(item, Sample):
            for sink in self._sinks:
                sink.sample(item)
        elif isinstance(item, RingEvent):
            for sink in self._sinks:
                sink.event(item.kind, item.detail, item.t_host_s)
        elif item.name == "snapshot":
            self.snapshot = {**self.snapshot, **item.args}
        elif item.name == "state":
            self._on_state(item.args)
        else:  # "failed" after ready (ready itself comes only once, at start)
            self._latch(f"the real-time process failed: {item.args.get('error')}")

    def _on_state(self, report: dict[str, Any]) -> None:
        if "log_path" in report:
            self.log_path = report["log_path"]
        if "last_result" in report:
            self.last_result = report["last_result"]
        self._set_state(report["state"], report["fault"])

    def _set_state(self, state: str, fault: str | None, *, locked: bool = False) -> None:
        """Change state (and the fault's reason) and tell the telemetry."""
        if locked:
            self.state, self.fault = state, fault
        else:
            with self._lock:
                self.state, self.fault = state, fault
        if self._sinks:
            status = self.status()
            for sink in self._sinks:
                sink.state(status)

    def _latch(self, reason: str) -> None:
        _log.error("fault: %s", reason)
        self._set_state(FAULT, reason)

    def on_signal(self, signum: int, frame: object = None) -> None:
        """Signal handler (SIGTERM, SIGINT): end the service (the main thread then ends the
        real-time process, which ends the experiment safely)."""
        self.stop_service.on_signal(signum)

    def _send(self, command: str, **args: Any) -> None:
        """Send ``command`` to the real-time process, or refuse the request that asked for it."""
        rt = self._rt
        if rt is None:
            raise RequestRefused(
                "wrong_state", "the real-time process is not running; clear starts it again"
            )
        if not rt.commands.send(command, **args):
            raise RequestRefused(
                "busy", "the real-time process takes no commands (its command ring is full)"
            )

    # ---- the control socket's thread -------------------------------------------------------------

    def handle(
        self, cmd: str, args: dict[str, Any], source: str = "the control socket"
    ) -> Reply | Callable[[], Reply | None]:
        """One request (from the control socket, or ``source``: Foxglove): checked here, applied
        by the main thread or the loop; a refused one raises :class:`RequestRefused` and changes
        nothing. ``source`` names where a stop or e-stop came from, in the log."""
        handler = getattr(self, f"_cmd_{cmd}", None) if cmd in COMMANDS else None
        if handler is None:
            raise RequestRefused(
                "unknown_command", f"unknown command {cmd!r}; one of {', '.join(COMMANDS)}"
            )
        try:
            return handler(args, source)  # type: ignore[no-any-return]
        except EcpRtError as e:
            raise RequestRefused("bad_argument", str(e)) from None

    def status(self) -> Reply:
        """The service's state as the ``status`` command reports it."""
        return {
            "state": self.state,
            "fault": self.fault,
            "controller": self.controller_name,
            "setpoint_qdo_m": self.cfg.qdo,
            "reference": None if self.reference is None else self.reference.spec(),
            "experiments": self.experiments,
            "log_path": self.log_path,
            "last_result": self.last_result,
            "uptime_s": time.monotonic() - self._started,
            **self.snapshot,
        }

    def _cmd_status(self, args: dict[str, Any], source: str) -> Reply:
        return self.status()

    def _wrong_state(self, what: str, allowed: str) -> RequestRefused:
        return RequestRefused(
            "wrong_state", f"cannot {what} while {self.state}: only while {allowed}"
        )

    def _cmd_start(self, args: dict[str, Any], source: str) -> Reply:
        controller = str(args.get("controller", self.controller_name))
        if controller not in CONTROLLERS:
            raise RequestRefused(
                "bad_argument",
                f"unknown controller {controller!r}; one of {', '.join(CONTROLLERS)}",
            )
        duration = args.get("duration_s")
        if duration is not None and not (isinstance(duration, (int, float)) and duration > 0):
            raise RequestRefused("bad_argument", f"duration_s must be > 0 s, got {duration!r}")
        reference = self.reference
        if "reference" in args:
            reference = _reference_of(str(args["reference"]))
        if reference is not None:
            check_reference(reference, self.cfg)
        try:
            check_log_dir(self.options.log_dir)
        except LogError as e:
            raise RequestRefused("log", str(e)) from None
        with self._lock:
            if self.state != IDLE:
                raise self._wrong_state("start", IDLE)
            self._send(
                "start",
                cfg=self.cfg,
                controller=controller,
                reference=detail_of(reference),
                duration_s=duration,
                request={"cmd": "start", **args},
                experiment=self.experiments + 1,
            )
            self._running_cfg = self.cfg
            self.experiments += 1
            self._set_state(ARMED, None, locked=True)
        return {"state": ARMED, "experiment": self.experiments}

    def _cmd_stop(self, args: dict[str, Any], source: str) -> Reply:
        if self.state != RUNNING:
            raise self._wrong_state("stop", RUNNING)
        self._send("stop", source=source)
        return {"state": self.state}

    def _cmd_estop(self, args: dict[str, Any], source: str) -> Reply:
        rt = self._rt
        if rt is None:  # no board open: nothing moves; the fault is latched (again)
            self._latch(f"e-stop requested over {source}; clear to go on")
        elif not rt.commands.send("estop", source=source) or rt.silent_s() > ESTOP_SILENT_S:
            rt.kill()  # it takes no commands: killed, the board's watchdog disables
            self._latch(
                f"e-stop requested over {source}: the real-time process took no command, so it "
                "was killed (the board's watchdog disables the amplifier); clear to go on"
            )
        return {"state": self.state}

    def _cmd_clear(self, args: dict[str, Any], source: str) -> Reply:
        if self.state != FAULT:
            raise self._wrong_state("clear", FAULT)
        if self._rt is None:
            self._main.put(self._restart_realtime)
        else:
            self._send("clear")
        return {"state": self.state, "clearing": True}

    def _restart_realtime(self) -> None:
        try:
            self._start_realtime()
        except (EcpRtError, OSError) as e:
            self._latch(f"clear failed: the real-time process cannot start: {e}")
            return
        self._set_state(IDLE, None)

    def _cmd_controller(self, args: dict[str, Any], source: str) -> Reply:
        name = str(args.get("name", ""))
        if name not in CONTROLLERS:
            raise RequestRefused(
                "bad_argument", f"unknown controller {name!r}; one of {', '.join(CONTROLLERS)}"
            )
        if self.state in (ARMED, RUNNING):
            raise self._wrong_state("change the controller", "idle or fault (between experiments)")
        self.controller_name = name
        return {"controller": name}

    def _cmd_reference(self, args: dict[str, Any], source: str) -> Reply:
        spec = args.get("spec")
        trajectory = None if spec in (None, "", "none") else _reference_of(str(spec))
        if self.state == ARMED:
            raise self._wrong_state("change the reference", "idle, fault or running")
        if self.state != RUNNING:
            if trajectory is not None:
                check_reference(trajectory, self.cfg)
            self.reference = trajectory
            return {"reference": detail_of(trajectory), "applied": "next experiment"}
        running = self._running_cfg
        base = self.cfg.qdo - running.qdo  # offsets from the set point as it is now
        change: Apply
        if trajectory is None:  # back to the set point from wherever the reference is
            change = self._move_to(base)
        else:
            online = replace(trajectory, base_m=base) if base else trajectory
            check_reference(online, running)
            change = SetReference(online.spec())
        self._change(EventKind.REFERENCE, {"reference": detail_of(trajectory)}, change)
        # for this experiment only: the next one starts with the reference set while idle
        return {"reference": detail_of(trajectory), "applied": "online", "until": "its end"}

    def _move_to(self, offset: float) -> MoveReference:
        """The change that moves the running experiment's reference from where it is to
        ``offset`` (from its configured set point), over controller.setpoint_ramp_s (at least
        0.2 s), then holds it there."""
        return MoveReference(offset, max(0.2, self._running_cfg.controller.setpoint_ramp_s))

    def _change(self, kind: str, detail: dict[str, Any], change: Apply) -> None:
        """Send a change of the running experiment, applied at the loop's next cycle boundary."""
        if self.state != RUNNING:
            raise self._wrong_state("change the running experiment", RUNNING)
        self._send("change", kind=kind, detail=detail, change=change)

    def _cmd_set(self, args: dict[str, Any], source: str) -> Reply:
        key, value = str(args.get("key", "")), args.get("value")
        section, _, name = key.partition(".")
        if not name:
            raise RequestRefused(
                "bad_argument", f"set takes KEY=VALUE with KEY as section.name, got {key!r}"
            )
        if name not in SCHEMA.get(section, {}):
            raise RequestRefused(
                "bad_argument",
                f"unknown configuration key {key!r} (`ecp-rt config --defaults` lists every key)",
            )
        running = self.state in (ARMED, RUNNING)
        if running and key not in ONLINE_KEYS:
            tunable = ", ".join(ONLINE_KEYS)
            when = (
                "never while running" if section in NEVER_WHILE_RUNNING else "between experiments"
            )
            raise RequestRefused(
                "wrong_state",
                f"{key} is not tunable online ({when}); online: {tunable}. Stop the experiment "
                "first.",
            )
        cfg = self.cfg.with_overrides({section: {name: value}}, f"set {key}")  # checks key, value
        if key == "setpoint.qdo" and running:
            return self._move_setpoint(cfg)
        self.cfg = cfg
        return {"key": key, "value": value, "applied": "next experiment"}

    def _move_setpoint(self, cfg: RigConfig) -> Reply:
        """A set point change while running: the reference moves from where it is to the new set
        point along a minimum-jerk path (:meth:`_move_to`). The next experiment starts with the
        new set point too."""
        if self.state != RUNNING:
            raise self._wrong_state("move the set point", RUNNING)
        running = self._running_cfg
        offset = cfg.qdo - running.qdo  # from the running experiment's configured set point
        check_reference(move(offset, 0.2), running)  # its start is where the reference is now
        self._change(EventKind.SETPOINT, {"setpoint.qdo": cfg.qdo}, self._move_to(offset))
        self.cfg = cfg
        return {"key": "setpoint.qdo", "value": cfg.qdo, "applied": "online"}

    def _cmd_wait(self, args: dict[str, Any], source: str) -> Reply | Callable[[], Reply | None]:
        timeout = float(args.get("timeout_s", math.inf))
        deadline = time.monotonic() + timeout

        def poll() -> Reply | None:
            if self.state not in (ARMED, RUNNING):
                return {"state": self.state, "fault": self.fault, "last_result": self.last_result}
            if time.monotonic() > deadline:
                return {"state": self.state, "timed_out": True}
            return None

        return poll


def _reference_of(text: str) -> Trajectory:
    """A client's reference; a ``pwl:file=PATH`` is refused: the service reads no files for its
    clients (it would read them with its own rights, and echo their lines in its errors)."""
    if text.strip().startswith(PWL_PREFIX):
        raise RequestRefused(
            "bad_argument",
            "the service reads no files for its clients: send a pwl reference as its points, "
            '{"kind": "pwl", "points": [[0, 0], [1, 0.005], ...]} (`ecp-rt ctl` reads '
            "pwl:file=PATH on your side and does so; the dashboard uploads the CSV)",
        )
    return parse_reference(text)


def detail_of(trajectory: Trajectory | None) -> dict[str, Any] | None:
    """A trajectory's spec, or None."""
    return None if trajectory is None else trajectory.spec()
