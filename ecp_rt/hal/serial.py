"""The ``serial`` backend: the ECP-210 interface board over a serial link.

The board (``firmware_bridge/``) streams one TELEMETRY frame per sample and takes one
FORCE_COMMAND per sample, COBS-framed with CRC-32C (``docs/protocol.md``; codec in
:mod:`ecp_rt.protocol`). The port is anything pyserial's ``serial_for_url`` opens: a device path
(``/dev/ttyACM0``, a pseudo-terminal of ``ecp-hil serve``) or a URL (``socket://host:port``, ...).

The protocol flows, link supervision and status mapping are shared with the CAN driver
(:class:`ecp_rt.hal.link.LinkBoard`); this module moves the serial frames.
"""

from __future__ import annotations

import io
import select
from typing import Any

import serial

from ecp_rt import protocol as p
from ecp_rt.config import RigConfig
from ecp_rt.hal.board import BoardInitError, BoardOperationError, BoardTimeout
from ecp_rt.hal.link import LinkBoard
from ecp_rt.hal.status_words import BoardWords, code_name

__all__ = ["SerialBoard", "create_board"]


def _failed(what: str, e: Exception) -> str:
    """``"read failed: <reason>"`` without doubling pyserial's own ``"read failed: "`` prefix."""
    text = str(e)
    return text if text.startswith(f"{what} failed") else f"{what} failed: {text}"


class SerialBoard(LinkBoard):
    """The interface board on a serial port (any pyserial URL or device path).

    Args:
        cfg: rig configuration.
        url: device path or pyserial URL.
        baudrate: UART rate (a USB CDC board ignores it).
    """

    def __init__(self, cfg: RigConfig, url: str, baudrate: int) -> None:
        super().__init__(cfg, url)
        self.url = url
        self.baudrate = baudrate
        self._port: Any = None
        self._fd: int | None = None
        self._seq = 0
        self._decoder = p.FrameDecoder()
        self._bad_seen = 0
        self._malformed_seen = 0
        self._replies: list[p.Ack] = []
        self._hello_reply: p.HelloReply | None = None

    # ---- port I/O ------------------------------------------------------------------------------

    def _connect(self) -> None:
        try:
            self._port = serial.serial_for_url(
                self.url,
                baudrate=self.baudrate,
                timeout=0,
                write_timeout=max(0.05, self.link_timeout_s),
                exclusive=True,
            )
        except (serial.SerialException, OSError, ValueError) as e:
            raise BoardInitError(f"cannot open the serial port {self.url!r}: {e}") from None
        try:
            self._fd = self._port.fileno()
        except (AttributeError, io.UnsupportedOperation, serial.SerialException):
            self._fd = None
        try:
            self._port.reset_input_buffer()
        except (serial.SerialException, OSError):
            pass
        self._decoder = p.FrameDecoder()
        self._bad_seen = self._malformed_seen = 0

    def _disconnect(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass

    def _write(self, frame: bytes) -> None:
        if self._dead is not None:
            raise BoardOperationError(self._dead)
        try:
            self._port.write(frame)
        except serial.SerialTimeoutException:
            raise self._lost(
                f"write timed out after {self._port.write_timeout * 1e3:g} ms (board not reading)"
            ) from None
        except (serial.SerialException, OSError) as e:
            raise self._lost(_failed("write", e)) from None

    def _send(self, msg: p.Message) -> int:
        self._seq = (self._seq + 1) & 0xFFFF
        self._write(p.encode_frame(msg, self._seq, leading_delimiter=True))
        return self._seq

    def _pump(self, timeout_s: float) -> bool:
        if self._dead is not None:
            raise BoardOperationError(self._dead)
        port = self._port
        try:
            if self._fd is not None:
                if timeout_s > 0.0:
                    ready, _, _ = select.select([self._fd], [], [], timeout_s)
                    if not ready:
                        return False
                data = port.read(4096)
            else:
                if port.timeout != timeout_s:
                    port.timeout = timeout_s
                data = port.read(1)
                if data:
                    port.timeout = 0
                    data += port.read(4096)
        except (serial.SerialException, OSError, ValueError, TypeError) as e:
            raise self._lost(_failed("read", e)) from None
        if not data:
            return False
        frames = self._decoder.feed(data)
        bad = self._decoder.stats.bad
        # charged before the chunk's samples are queued: they carry a fault it causes
        if bad != self._bad_seen:
            if self.monitor is not None:
                self.monitor.bad_frame(bad - self._bad_seen)
            self._bad_seen = bad
            malformed = sum(self._decoder.stats.by_reason.get(r, 0) for r in p.CRC_VALID_REJECTS)
            if malformed != self._malformed_seen:
                self._malformed_seen = malformed
                self.latch_protocol_fault(
                    "a CRC-valid frame the host cannot decode (reserved header byte, unknown type, "
                    "wrong length or a "
                    f"reserved field set; rejects so far: {self._decoder.stats.by_reason}): the "
                    "board speaks another protocol"
                )
        for frame in frames:
            self._dispatch(frame)
        return True

    def _dispatch(self, frame: p.Frame) -> None:
        msg = frame.message
        self._counters["frames_received"] += 1
        if isinstance(msg, p.Telemetry):
            words = BoardWords(msg.status, msg.faults, msg.inputs)
            self._on_telemetry(
                frame.seq,
                msg.time_us,
                msg.enc,
                msg.force_mn,
                words,
                msg.cmd_seq,
                msg.cmd_lag,
                msg.rx_bad,
            )
        elif isinstance(msg, p.Ack):  # ACK or NACK
            if isinstance(msg, p.Nack):
                self._counters["nacks"] += 1
            if len(self._replies) > 64:
                del self._replies[:32]
            self._replies.append(msg)
        elif isinstance(msg, p.FaultReport):
            self._on_fault_report(msg.faults, p.undefined_bits(msg))
        elif isinstance(msg, p.HelloReply):
            self._hello_reply = msg
        else:  # a host->board type: an echo or a second host on the line
            self._counters["unexpected_frames"] += 1
            if self.monitor is not None:
                self.monitor.error()

    def _request(self, msg: p.Message, timeout_s: float) -> p.Ack:
        """Send ``msg`` and wait for the ACK/NACK answering it, resending up to three times."""

        def send() -> int:
            self._replies.clear()
            return self._send(msg)

        def answer(seq: int) -> p.Ack | None:
            return next((r for r in self._replies if r.type == msg.TYPE and r.seq == seq), None)

        reply = self._exchange(send, answer, timeout_s)
        if reply is None:
            raise BoardTimeout(
                f"no answer from the board ({self.where}) to {p.MsgType(msg.TYPE).name} after "
                f"{self.REQUEST_ATTEMPTS} attempts of {timeout_s * 1e3:.0f} ms"
            )
        return reply

    # ---- protocol flows ------------------------------------------------------------------------

    def _hello(self) -> p.HelloReply:
        timeout = 0.25

        def send() -> int:
            self._hello_reply = None
            self._replies.clear()
            return self._send(p.Hello())

        def answer(seq: int) -> p.HelloReply | None:
            if any(
                r.type == p.MsgType.HELLO and r.seq == seq and r.code == p.AckCode.VERSION
                for r in self._replies
            ):
                raise self._version_refused()
            return self._hello_reply

        reply = self._exchange(send, answer, timeout)
        if reply is not None:
            return reply
        echo = (
            " (our own frames came back: a loopback, or TX wired to RX)"
            if self._counters["unexpected_frames"]
            else ""
        )
        raise BoardTimeout(
            f"no HELLO_REPLY from {self.url!r} within {self.REQUEST_ATTEMPTS} x "
            f"{timeout * 1e3:.0f} ms{echo}: is the "
            "interface board connected and powered, is this its port, is the baud rate "
            f"({self.baudrate}) right?"
        )

    def _configure(self, cfg: p.Config) -> None:
        reply = self._request(cfg, 0.1)
        if reply.code != p.AckCode.OK:
            raise BoardInitError(f"the board refused CONFIG ({code_name(reply.code)}): {cfg}")

    def _clear_faults(self) -> tuple[int, int]:
        reply = self._request(p.ClearFault(0xFFFF), 0.1)
        return reply.code, self._last_faults

    def _zero(self, mask: int) -> int:
        return self._request(p.Zero(mask), 0.1).code

    def _send_force(self, force_mn: int, answers: int, enable: bool) -> int:
        seq = self._send(p.ForceCommand(force_mn, answers & 0xFFFF, enable))
        self._note_command(seq)
        return seq

    def _send_estop(self) -> None:
        self._send(p.Estop())

    def _continue_after(self, cmd_seq: int) -> None:
        self._seq = cmd_seq & 0xFFFF

    def link_stats(self) -> dict[str, Any]:
        """Link counters (see :meth:`LinkBoard.link_stats`) plus the decoder's bad frames by
        reason."""
        out = super().link_stats()
        for reason, n in self._decoder.stats.by_reason.items():
            out[f"bad_{reason}"] = n
        return out


def create_board(cfg: RigConfig, port: str | None = None) -> SerialBoard:
    """The serial board of ``cfg`` (HAL entry point): ``port`` overrides ``board.serial_port``."""
    return SerialBoard(
        cfg, port if port is not None else cfg.board.serial_port, cfg.board.serial_baudrate
    )
