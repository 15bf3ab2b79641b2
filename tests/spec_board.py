"""An interface board written from docs/protocol.md and firmware_bridge/ecp210.dbc, not from the
firmware core.

The fail-closed tests run the daemon against it instead of the project's own virtual rig, so that
what they check is the daemon against the spec, not the daemon against the firmware it was written
with. It speaks the protocol on one of three links, in a thread of the test process:

- ``serial``: the COBS frames on a pseudo-terminal (the daemon opens :attr:`SpecBoard.port`);
- ``can``: python-can's ``virtual`` bus (in-process only: :attr:`port` is the channel);
- ``slcan``: the CAN frames behind an SLCAN adapter on a pseudo-terminal (``hil.slcan``);
- ``port``: the serial link without a thread or a pty, as a pyserial-like object (:class:`SpecPort`)
  whose reads tick the board when nothing is buffered: deterministic and fast, for property tests.

It does what the spec says a board does (sessions, CONFIG, enable on a fresh command, one telemetry
sample per 1 ms tick with the board time ``sample * 1000`` us, the force command applied at the next
tick), with no plant: the encoder counts stay where they are. A :class:`Script` makes it misbehave
from a chosen sample on: words the host must not accept (and the board keeps applying force
meanwhile, as a broken board would), FAULT frames, lost or corrupted frames, a jump of its sample
counter, silence, an absurd HELLO reply. Every force command it receives is recorded
(:attr:`SpecBoard.commands`), so a test can say what the host commanded after it read a faulted
sample.
"""

from __future__ import annotations

import io
import os
import select
import struct
import threading
import time
import tty
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import can

from ecp_rt import protocol as p
from hil.slcan import SlcanAdapter

PERIOD_S = 1e-3
S, F = p.Status, p.Fault


@dataclass
class Script:
    """What the board does wrong. ``after``: samples after the first enable at which it starts (that
    sample is :attr:`SpecBoard.fault_sample`); everything else is off by default."""

    after: int = 200
    status_or: int = 0  # bits added to the telemetry status
    status: int | None = None  # the status word reported instead (after status_or)
    faults: int | None = None  # the fault word reported in telemetry instead of the board's own
    inputs: int | None = None  # the inputs word reported (serial)
    fault_frame: int | None = None  # a FAULT frame with this fault word at the fault sample
    fault_frame_first: bool = False  # ... sent before that sample's telemetry (else after it)
    drop_telem_b: bool = False  # CAN: the fault sample's TELEM_B is lost
    silent: bool = False  # from the fault sample on: no more telemetry (the board still runs)
    disconnect: bool = False  # at the fault sample: the link goes away (pty closed)
    # from the fault sample on, every n-th telemetry frame arrives with a bad CRC
    corrupt_every: int = 0
    seq_jump: int = 0  # at the fault sample the sample counter jumps forward by this
    # at the fault sample: a CRC-valid TELEMETRY with its reserved field set (serial), a TELEM_B one
    # byte short (CAN and SLCAN: the frame has passed the bus's CRC-15 as every CAN frame has)
    malformed: bool = False
    hello: dict[str, Any] = field(default_factory=dict)  # HELLO_REPLY fields to replace


class Command(NamedTuple):
    """A force command as the board received it."""

    board_sample: int  # the board's sample count when it arrived (the next tick consumes it)
    seq: int
    force_mn: int
    answers: int  # the sample it was computed from (16 bits on serial, 8 on CAN)
    enable: bool


def hello_reply(**changes: Any) -> p.HelloReply:
    """A valid reply of a 1 kHz ECP-210 board with 226 600 counts/m; ``changes`` replace fields."""
    base: dict[str, Any] = dict(
        proto_major=p.PROTO_MAJOR,
        proto_minor=p.PROTO_MINOR,
        fw_version=(9, 9, 9),
        dac_bits=12,
        caps=int(p.Caps.SERIAL | p.Caps.CAN | p.Caps.LIMIT_SWITCHES),
        sample_period_us=1000,
        counts_per_m=(226600.0, 226600.0),
        force_limit_max_mn=15000,
        force_limit_mn=10000,
        dac_full_scale_mn=20000,
        watchdog_min_us=3000,
        watchdog_max_us=1_000_000,
        watchdog_us=20000,
    )
    base.update(changes)
    return p.HelloReply(**base)


class SpecBoard:
    """The board on ``link`` (``serial``, ``can``, ``slcan``), misbehaving as ``script`` says; a
    context manager."""

    def __init__(
        self, link: str, script: Script | None = None, counts: tuple[int, int] = (-4532, -4532)
    ) -> None:
        self.link = link
        self.script = script if script is not None else Script()
        # -2 cm on both carts: inside the travel, near the paper's initial state
        self.counts = counts
        self.commands: list[Command] = []
        self.applied: list[
            tuple[int, bool, int]
        ] = []  # (sample, enabled, force_mn) per tick with a session
        self.fault_sample: int | None = None
        self.first_enabled: int | None = None
        self.errors: list[str] = []
        self.estops = 0
        self.sample = 0
        self._session = self._configured = self._enabled = False
        self._faults = 0
        self._cmd: Command | None = None
        self._fresh = False
        self._last_cmd_tick = 0
        self._watchdog_ticks = 20  # the default 20 ms, until a CONFIG sets it
        self._cmd_valid = False
        self._event_seq = 0
        self._staged: dict[int, int] = {}
        self._sporadic: list[tuple[int, bytes]] = []  # CAN frames, one per tick
        self._stop = threading.Event()
        self._closed = False
        self.out = bytearray()  # the "port" link's bytes to the host
        if link == "port":
            self.port = "spec-port"
            self._decoder = p.FrameDecoder()
        elif link == "serial" or link == "slcan":
            self._master, self._slave = os.openpty()
            tty.setraw(self._slave)
            os.set_blocking(self._master, False)
            self.port = os.ttyname(self._slave)
            self._decoder = p.FrameDecoder()
            self._adapter = SlcanAdapter()
        elif link == "can":
            self.port = f"spec-board-{id(self)}"
            self._bus = can.Bus(interface="virtual", channel=self.port)
        else:
            raise ValueError(f"unknown link {link!r}")
        self._thread = threading.Thread(target=self._run, name=f"spec-board-{link}", daemon=True)

    # ---- life cycle ------------------------------------------------------------------------------

    def __enter__(self) -> SpecBoard:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the board's thread and release the link (idempotent)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5)
        self._close_link()
        if self.link == "can":
            self._bus.shutdown()

    def _close_link(self) -> None:
        if self._closed or self.link in ("can", "port"):
            self._closed = True
            return
        self._closed = True
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def _run(self) -> None:
        t0 = time.monotonic()
        try:
            while not self._stop.is_set():
                deadline = (
                    t0
                    + (self.sample - self.script.seq_jump * (self.fault_sample is not None))
                    * PERIOD_S
                )
                while True:
                    left = deadline - time.monotonic()
                    self._receive(max(0.0, left))
                    if left <= 0.0:
                        break
                self._tick()
        except Exception as e:
            self.errors.append(f"{type(e).__name__}: {e}")

    # ---- receiving -------------------------------------------------------------------------------

    def _receive(self, timeout: float) -> None:
        if self._closed:
            time.sleep(timeout)
            return
        if self.link == "can":
            msg = self._bus.recv(timeout)
            while msg is not None:
                if not msg.is_extended_id:
                    self._can_in(msg.arbitration_id, bytes(msg.data))
                msg = self._bus.recv(0.0)
            return
        ready, _, _ = select.select([self._master], [], [], timeout)
        if not ready:
            return
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, OSError):
            return
        if self.link == "serial":
            self.feed_serial(data)
        else:
            replies, frames = self._adapter.feed(data)
            self._write(replies)
            for arb, payload in frames:
                self._can_in(arb, payload)

    def feed_serial(self, data: bytes) -> None:
        """Bytes from the host on the serial link."""
        for frame in self._decoder.feed(data):
            self._serial_in(frame)

    def _serial_in(self, frame: p.Frame) -> None:
        m = frame.message
        if isinstance(m, p.Hello):
            self._hello(m.proto_major)
            self._serial_out(self._reply(), self._next_event())
            if m.proto_major != p.PROTO_MAJOR:
                self._serial_out(
                    p.Nack(p.MsgType.HELLO, frame.seq, p.AckCode.VERSION), self._next_event()
                )
        elif isinstance(m, p.ForceCommand):
            self._command(frame.seq, m.force_mn, m.answers, m.enable)
        elif isinstance(m, p.Config):
            self._configured = not self._enabled
            self._watchdog_ticks = m.watchdog_us // 1000
            code = p.AckCode.OK if self._configured else p.AckCode.BUSY
            self._serial_out(
                p.Ack(p.MsgType.CONFIG, frame.seq, code)
                if code == 0
                else p.Nack(p.MsgType.CONFIG, frame.seq, code),
                self._next_event(),
            )
        elif isinstance(m, p.ClearFault):
            self._faults &= ~m.mask
            self._serial_out(p.Ack(p.MsgType.CLEAR_FAULT, frame.seq), self._next_event())
        elif isinstance(m, p.Estop):
            self._estop()
            self._serial_out(p.Ack(p.MsgType.ESTOP, frame.seq), self._next_event())
        elif isinstance(m, p.Zero):
            self._serial_out(p.Ack(p.MsgType.ZERO, frame.seq), self._next_event())

    def _can_in(self, arb: int, data: bytes) -> None:
        if arb == p.CanId.ESTOP:
            self._estop()
            self._sporadic.append(_can(p.CanAck(p.MsgType.ESTOP, p.AckCode.OK, 0)))
        elif arb == p.CanId.FORCE_CMD and len(data) == 5 and not data[4] & ~1:
            force, seq, answers, flags = struct.unpack("<hBBB", data)
            self._command(seq, force, answers, bool(flags & 1))
        elif arb == p.CanId.CONTROL and len(data) == 4:
            op, seq, arg = struct.unpack("<BBH", data)
            if op == p.CanOp.HELLO:
                self._hello(arg & 0xFF)
                code = p.AckCode.OK if arg & 0xFF == p.PROTO_MAJOR else p.AckCode.VERSION
                self._sporadic.append(_can(p.CanAck(p.MsgType.HELLO, code, seq)))
                self._sporadic += [_can(page) for page in p.info_pages(self._reply())]
            elif op == p.CanOp.CLEAR_FAULT:
                self._faults &= ~arg
                self._sporadic.append(_can(p.CanAck(p.MsgType.CLEAR_FAULT, p.AckCode.OK, seq)))
            elif op == p.CanOp.ZERO:
                self._sporadic.append(_can(p.CanAck(p.MsgType.ZERO, p.AckCode.OK, seq)))
        elif arb == p.CanId.CONFIG and len(data) == 5:
            page, value = struct.unpack("<BI", data)
            if page == p.CanConfigPage.COMMIT:
                self._configured = not self._enabled
                self._watchdog_ticks = self._staged.get(p.CanConfigPage.WATCHDOG_US, 20000) // 1000
            else:
                self._staged[page] = value
            self._sporadic.append(_can(p.CanAck(p.MsgType.CONFIG, p.AckCode.OK, page)))

    # ---- board behaviour (docs/protocol.md section 5) --------------------------------------------

    def _reply(self) -> p.HelloReply:
        return hello_reply(**self.script.hello)

    def _hello(self, major: int) -> None:
        self._enabled = False
        self._session = major == p.PROTO_MAJOR
        self._cmd_valid = False

    def _command(self, seq: int, force_mn: int, answers: int, enable: bool) -> None:
        cmd = Command(self.sample, seq, force_mn, answers, enable)
        self.commands.append(cmd)
        if self._cmd is not None and self._cmd.seq == seq:
            return  # a duplicate
        self._cmd, self._fresh, self._cmd_valid = cmd, True, True

    def _estop(self) -> None:
        self.estops += 1
        self._faults |= F.ESTOP
        self._enabled = False

    def tick(self) -> None:
        """One board tick (the ``port`` link's reads call it; the other links tick in their
        thread)."""
        self._tick()

    def _tick(self) -> None:
        s = self.script
        if self._fresh:
            self._fresh = False
            self._last_cmd_tick = self.sample
            assert self._cmd is not None
            self._enabled = (
                self._cmd.enable and self._session and not self._faults & p.DISABLING_FAULTS
            )
            if self._enabled and self.first_enabled is None:
                self.first_enabled = self.sample
        if self._enabled and self.sample - self._last_cmd_tick > self._watchdog_ticks:
            self._faults |= F.WATCHDOG
            self._enabled = False
        force = (
            max(-10000, min(10000, self._cmd.force_mn))
            if self._enabled and self._cmd is not None
            else 0
        )
        faulted = self.first_enabled is not None and self.sample >= self.first_enabled + s.after
        if faulted and self.fault_sample is None:
            self.sample += s.seq_jump
            self.fault_sample = self.sample
            if s.disconnect:
                self._close_link()
        if self._session:
            self.applied.append((self.sample, self._enabled, force))
            self._telemetry(force, faulted)
        self._send_sporadic()
        self.sample += 1

    def _words(self, faulted: bool) -> tuple[int, int, int]:
        st = (
            S.SESSION
            | (S.CONFIGURED if self._configured else 0)
            | (S.ENABLED if self._enabled else 0)
        )
        st |= S.FAULT if self._faults & p.DISABLING_FAULTS else 0
        st |= S.WARNING if self._faults & p.WARNING_FAULTS else 0
        faults, inputs = self._faults, 0
        if faulted:
            st |= self.script.status_or
            faults = self.script.faults if self.script.faults is not None else faults
            inputs = self.script.inputs if self.script.inputs is not None else inputs
            st = self.script.status if self.script.status is not None else st
        return int(st), int(faults), int(inputs)

    def _telemetry(self, force: int, faulted: bool) -> None:
        s = self.script
        if self._closed or (faulted and s.silent):
            return
        status, faults, inputs = self._words(faulted)
        first = faulted and self.sample == self.fault_sample
        if first and s.fault_frame is not None and s.fault_frame_first:
            self._fault_frame(status, s.fault_frame)
        n = self.sample - (self.fault_sample or 0)
        corrupt = faulted and s.corrupt_every and n % s.corrupt_every == 0
        lag = (
            255
            if not self._cmd_valid or self._cmd is None
            else min(255, (self.sample - self._cmd.answers) & 0xFF)
        )
        cmd_seq = self._cmd.seq if self._cmd is not None else 0
        if self.link in ("serial", "port"):
            lag = (
                255
                if not self._cmd_valid or self._cmd is None
                else min(255, (self.sample - self._cmd.answers) & 0xFFFF)
            )
            tel = p.Telemetry(
                self.sample * 1000 & 0xFFFFFFFF,
                self.counts,
                force,
                status,
                faults,
                cmd_seq,
                lag,
                inputs,
                0,
            )
            wire = p.encode_frame(tel, self.sample & 0xFFFF, leading_delimiter=True)
            if first and s.malformed:
                wire = _serial_frame(
                    p.MsgType.TELEMETRY, self.sample & 0xFFFF, tel.pack()[:-2] + b"\x01\x00"
                )
            self._write(_spoil(wire) if corrupt else wire)
        else:
            a = p.CanTelemetryA(*self.counts, cmd_seq & 0xFF, self.sample & 0xFF)
            b = p.CanTelemetryB(
                self.sample * 1000 & 0xFFFFFF,
                status & 0xFF,
                faults & 0xFF,
                force,
                self.sample & 0xFF,
            )
            self._can_out(*_can(a), corrupt=bool(corrupt))
            arb_b, data_b = _can(b)
            if first and s.malformed:
                data_b = data_b[:-1]
            if not (first and s.drop_telem_b):
                self._can_out(arb_b, data_b, corrupt=bool(corrupt))
        if first and s.fault_frame is not None and not s.fault_frame_first:
            self._fault_frame(status, s.fault_frame)

    def _fault_frame(self, status: int, faults: int) -> None:
        if self.link in ("serial", "port"):
            self._serial_out(
                p.FaultReport(
                    self.sample * 1000 & 0xFFFFFFFF, faults, faults, status, self.sample & 0xFFFF
                ),
                self._next_event(),
            )
        else:
            self._can_out(*_can(p.CanFault(faults, faults, self.sample & 0xFF)))

    # ---- sending ---------------------------------------------------------------------------------

    def _next_event(self) -> int:
        self._event_seq = (self._event_seq + 1) & 0xFFFF
        return self._event_seq

    def _serial_out(self, msg: p.Message, seq: int) -> None:
        self._write(p.encode_frame(msg, seq, leading_delimiter=True))

    def _send_sporadic(self) -> None:
        if self._sporadic:
            self._can_out(*self._sporadic.pop(0))

    def _can_out(self, arb: int, data: bytes, corrupt: bool = False) -> None:
        if self._closed:
            return
        if self.link == "can":
            if not corrupt:
                self._bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
            return
        line = self._adapter.encode(arb, data)
        if line is not None:
            self._write(line.replace(b"t", b"\x85", 1) if corrupt else line)

    def _write(self, data: bytes) -> None:
        if self._closed or not data:
            return
        if self.link == "port":
            self.out += data
            return
        try:
            os.write(self._master, data)
        except (BlockingIOError, OSError):
            pass

    # ---- what the host did -----------------------------------------------------------------------

    def enabled_force_after_fault(self, grace: int = 0) -> list[Command]:
        """Commands with ENABLE and a nonzero force computed from the fault sample + ``grace`` or
        later."""
        assert self.fault_sample is not None
        out = []
        for c in self.commands:
            answered = _unwrap(
                c.answers, c.board_sample, 8 if self.link in ("can", "slcan") else 16
            )
            if answered >= self.fault_sample + grace and c.enable and c.force_mn != 0:
                out.append(c)
        return out


def _unwrap(low: int, upto: int, bits: int) -> int:
    """The largest number <= ``upto`` whose low ``bits`` are ``low``."""
    mod = 1 << bits
    return upto - ((upto - low) % mod)


def _can(msg: p.CanMessage) -> tuple[int, bytes]:
    return p.can_encode(msg)


def _serial_frame(mtype: int, seq: int, payload: bytes) -> bytes:
    """A wire frame with any payload (a valid CRC over whatever it holds)."""
    raw = struct.pack("<BBH", mtype, 0, seq) + payload
    raw += struct.pack("<I", p.crc32c(raw))
    return b"\x00" + p.cobs_encode(raw) + b"\x00"


def _spoil(wire: bytes) -> bytes:
    """The frame with one bit flipped in its last byte before the delimiter (the CRC no longer
    matches)."""
    body = bytearray(wire)
    body[-2] ^= 0x01 if body[-2] != 0x01 else 0x02
    return bytes(body)


class SpecPort:
    """A pyserial-like port whose far end is a :class:`SpecBoard` on the ``port`` link (no thread,
    no pty).

    A read that finds nothing buffered and may wait (``timeout`` > 0) runs one board tick: board
    time advances as fast as the host reads, and a non-blocking read finds the line quiet.
    """

    def __init__(self, board: SpecBoard) -> None:
        assert board.link == "port"
        self.board = board
        self.timeout: float | None = 0.0
        self.write_timeout = 0.05

    def fileno(self) -> int:
        raise io.UnsupportedOperation("no file descriptor")

    def reset_input_buffer(self) -> None:
        self.board.out.clear()

    def write(self, data: bytes) -> int:
        self.board.feed_serial(bytes(data))
        return len(data)

    def read(self, n: int) -> bytes:
        out = self.board.out
        if not out and self.timeout:
            self.board.tick()
        data = bytes(out[:n])
        del out[:n]
        return data

    def close(self) -> None:
        self.board.close()
