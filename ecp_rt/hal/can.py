"""The ``can`` backend: the ECP-210 interface board on a CAN bus (wire protocol 2.0, CAN mapping).

The board sends TELEM_A + TELEM_B (same 8-bit ``seq``) every sample and takes one FORCE_CMD per
sample (IDs and signals: ``firmware_bridge/ecp210.dbc``, ``docs/protocol.md`` section 7). The bus is
anything python-can opens by interface name: ``slcan`` (a USB-CAN adapter, or ``ecp-hil serve
--transport slcan``), ``socketcan``, ``pcan``, ``virtual`` (in-process), ... from
``board.can_interface``, ``board.can_channel`` (``port`` overrides it) and ``board.can_bitrate``.

The protocol flows, supervision and status mapping are those of the serial driver
(:class:`ecp_rt.hal.link.LinkBoard`); what differs on CAN:

- handshake: CONTROL(HELLO) answered by ACK(HELLO) and then the 11 INFO pages of the HELLO reply
  (one per board tick); only pages after the ACK count, so a stale reply is never taken for this
  one, and a board that sends the pages without the ACK (protocol 1.0) is refused with what came;
- configuration: the CONFIG pages one at a time, each acknowledged, then COMMIT (stop-and-wait);
- narrower fields: counts int24, board time 24 bits, seq 8 bits (unwrapped with the board time),
  status and faults as their low bytes; the full fault word comes with the board's FAULT frames.
  status.FAULT (bit 7) says that a disabling fault is latched, whatever its bit number, so the
  host stops on it without depending on a FAULT frame or on the order the frames arrive in;
- CAN's CRC drops corrupted frames in the controller, so a frame on one of the board's IDs that
  reaches the driver and fails decoding (wrong DLC, unknown page) is not noise: it is counted as a
  bad frame and fails closed (a latched protocol fault, docs/protocol.md 1.1), like a CRC-valid
  serial frame the host cannot decode. A line the adapter's driver cannot parse (noise on an SLCAN
  adapter's serial side, which has no checksum) is counted as a bad frame only; frames from
  another node on the board's host-side IDs (another controller commanding the board) are link
  errors.
"""

from __future__ import annotations

from typing import Any

import can

from ecp_rt import protocol as p
from ecp_rt.config import RigConfig
from ecp_rt.hal.board import BoardInitError, BoardOperationError, BoardTimeout
from ecp_rt.hal.link import LinkBoard
from ecp_rt.hal.slcan import SlcanBus, SlcanLineError
from ecp_rt.hal.status_words import BoardWords, code_name

__all__ = ["CanBoard", "create_board"]

_BOARD_IDS = (p.CanId.FAULT, p.CanId.TELEM_A, p.CanId.TELEM_B, p.CanId.ACK, p.CanId.INFO)
_HOST_IDS = (p.CanId.ESTOP, p.CanId.FORCE_CMD, p.CanId.CONTROL, p.CanId.CONFIG)


class CanBoard(LinkBoard):
    """The interface board on a python-can bus.

    Args:
        cfg: rig configuration.
        interface: python-can interface name (``slcan``, ``socketcan``, ``virtual``, ...).
        channel: the interface's channel (for ``slcan`` the adapter's serial device).
        bitrate: CAN bit rate (1 Mbit/s for the board).
        bus_kwargs: further keyword arguments for ``can.Bus`` (e.g. ``sleep_after_open`` for slcan).
    """

    SEQ_BITS = 8
    TIME_BITS = 24
    LINK = "CAN"
    LINK_CAP = p.Caps.CAN

    def __init__(
        self,
        cfg: RigConfig,
        interface: str,
        channel: str,
        bitrate: int,
        bus_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(cfg, f"{interface}:{channel}")
        self.interface = interface
        self.channel = channel
        self.bitrate = bitrate
        self.bus_kwargs = dict(bus_kwargs or {})
        self._bus: can.BusABC | None = None
        self._cmd_seq = 0
        self._ctl_seq = 0
        self._pairer = p.CanTelemetryPairer()
        self._acks: list[p.CanAck] = []
        self._info = p.InfoAssembler()
        self._hello_reply: p.HelloReply | None = None
        # the HELLO whose ACK came: INFO pages after it are its reply
        self._hello_seq: int | None = None
        # INFO pages that came while no ACK(HELLO) had come (a protocol 1.0 board sends no ACK), and
        # the version their page 0 named: what the refusal says
        self._stray_info = 0
        self._stray_version: tuple[int, int] | None = None
        self._faults_hi = 0  # fault bits above the low byte, from FAULT frames
        self._answered = [0] * 256  # the sample seq each command seq answered (for the command lag)
        self._can_counters: dict[str, int] = {
            "bad_decode": 0,
            "bad_adapter": 0,
            "adapter_refused": 0,
            "other_host_frames": 0,
            "ignored": 0,
        }

    # ---- bus I/O -------------------------------------------------------------------------------

    def _connect(self) -> None:
        filters = [
            {"can_id": int(i), "can_mask": 0x7FF, "extended": False}
            for i in (*_BOARD_IDS, *_HOST_IDS)
        ]
        try:
            # python-can's, with a non-blocking, noise-proof receive side
            if self.interface == "slcan":
                self._bus = SlcanBus(
                    self.channel, bitrate=self.bitrate, can_filters=filters, **self.bus_kwargs
                )
            else:
                self._bus = can.Bus(
                    interface=self.interface,
                    channel=self.channel,
                    bitrate=self.bitrate,
                    can_filters=filters,
                    **self.bus_kwargs,
                )
        except (can.CanError, OSError, ValueError, ImportError, TypeError) as e:
            raise BoardInitError(
                f"cannot open CAN interface {self.interface!r} channel {self.channel!r}: {e}"
            ) from None
        self._pairer = p.CanTelemetryPairer()
        self._info = p.InfoAssembler()

    def _disconnect(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except Exception:
                pass

    def _send_frame(self, msg: p.CanMessage) -> None:
        if self._dead is not None:
            raise BoardOperationError(self._dead)
        assert self._bus is not None
        arb, data = p.can_encode(msg)
        try:
            self._bus.send(
                can.Message(arbitration_id=arb, data=data, is_extended_id=False),
                timeout=max(0.01, self.link_timeout_s),
            )
        except (can.CanError, OSError, ValueError) as e:
            raise self._lost(f"send failed: {e}") from None

    def _pump(self, timeout_s: float) -> bool:
        if self._dead is not None:
            raise BoardOperationError(self._dead)
        assert self._bus is not None
        got = False
        wait = timeout_s
        while True:
            try:
                msg = self._bus.recv(wait)
            except SlcanLineError as e:
                # a line the adapter's driver cannot parse (noise on the adapter's
                # serial side), or the
                # adapter refusing one of our commands (BEL): counted, the line
                # dropped, the link goes on
                self._can_counters["adapter_refused" if e.refused else "bad_adapter"] += 1
                if self.monitor is not None and e.refused:
                    self.monitor.error()
                elif self.monitor is not None:
                    self.monitor.bad_frame()
                got = True
                wait = 0.0
                continue
            except (can.CanOperationError, OSError) as e:
                raise self._lost(f"receive failed: {e}") from None
            except (ValueError, IndexError, UnicodeDecodeError, can.CanError):
                # another interface's driver failing on a frame it cannot parse: the same
                self._can_counters["bad_adapter"] += 1
                if self.monitor is not None:
                    self.monitor.bad_frame()
                got = True
                wait = 0.0
                continue
            if msg is None:
                return got
            got = True
            wait = 0.0
            self._dispatch(msg)

    def _dispatch(self, msg: can.Message) -> None:
        cc = self._can_counters
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
            cc["ignored"] += 1
            return
        arb = msg.arbitration_id
        if arb in _HOST_IDS:  # another node commanding our board
            cc["other_host_frames"] += 1
            if self.monitor is not None:
                self.monitor.error()
            return
        try:
            m = p.can_decode(arb, bytes(msg.data))
        except p.ProtocolError as e:
            if e.reason == "type":
                cc["ignored"] += 1
                return
            cc["bad_decode"] += 1
            if self.monitor is not None:
                self.monitor.bad_frame()
            # not noise: the bus delivers only frames that passed their CRC-15, so a frame on one
            # of the board's IDs that does not decode is a board speaking another layout
            self.latch_protocol_fault(
                f"a CRC-valid frame the host cannot decode (CAN ID 0x{arb:03x}, {e}; every CAN "
                "frame has passed its CRC-15): the board speaks another protocol"
            )
            return
        self._counters["frames_received"] += 1
        if isinstance(m, (p.CanTelemetryA, p.CanTelemetryB)):
            s = self._pairer.feed(m)
            if s is not None:
                words = BoardWords(s.status, s.faults | self._faults_hi, None, narrow=True)
                lag = (s.seq - self._answered[s.cmd_seq]) & 0xFF
                self._on_telemetry(
                    s.seq, s.time_us24, s.enc, s.force_mn, words, s.cmd_seq, lag, None
                )
        elif isinstance(m, p.CanAck):
            if m.code != p.AckCode.OK:
                self._counters["nacks"] += 1
            if m.kind == p.MsgType.HELLO and m.ref == self._hello_seq and m.code == p.AckCode.OK:
                self._info = p.InfoAssembler()  # the reply to this HELLO starts now
                self._hello_seq = None
            if len(self._acks) > 64:
                del self._acks[:32]
            self._acks.append(m)
        elif isinstance(m, p.CanFault):
            self._faults_hi = m.faults & 0xFF00
            self._on_fault_report(m.faults, p.undefined_bits(m))
        elif isinstance(m, p.CanInfo):
            if self._hello_seq is not None:  # not (yet) a reply to our HELLO
                self._stray_info += 1
                if m.page == p.CanInfoPage.VERSIONS:
                    self._stray_version = (m.raw[0], m.raw[1])
                return
            reply = self._info.feed(m)
            if reply is not None:
                self._hello_reply = reply

    def _request(self, msg: p.CanMessage, kind: int, ref: int, timeout_s: float) -> p.CanAck:
        """Send ``msg`` and wait for the ACK with ``kind``/``ref``, resending up to three times."""

        def send() -> int:
            self._acks.clear()
            self._send_frame(msg)
            return ref

        def answer(ref_: int) -> p.CanAck | None:
            return next((a for a in self._acks if a.kind == kind and a.ref == ref_), None)

        ack = self._exchange(send, answer, timeout_s)
        if ack is None:
            raise BoardTimeout(
                f"no answer from the board ({self.where}) to {type(msg).__name__} after "
                f"{self.REQUEST_ATTEMPTS} attempts of {timeout_s * 1e3:.0f} ms"
            )
        return ack

    def _next_ctl(self) -> int:
        self._ctl_seq = (self._ctl_seq + 1) & 0xFF
        return self._ctl_seq

    # ---- protocol flows ------------------------------------------------------------------------

    def _hello(self) -> p.HelloReply:
        timeout = 0.3  # 11 INFO pages, one per board tick

        def send() -> int:
            self._hello_reply = None
            self._info = p.InfoAssembler()
            self._acks.clear()
            self._stray_info, self._stray_version = 0, None
            seq = self._hello_seq = self._next_ctl()
            self._send_frame(p.CanControl.hello(seq))
            return seq

        def answer(seq: int) -> p.HelloReply | None:
            if any(
                a.kind == p.MsgType.HELLO and a.ref == seq and a.code == p.AckCode.VERSION
                for a in self._acks
            ):
                raise self._version_refused()
            return self._hello_reply

        reply = self._exchange(send, answer, timeout)
        if reply is not None:
            return reply
        if self._stray_info:
            raise self._unacknowledged(
                f"{self.REQUEST_ATTEMPTS} attempts of {timeout * 1e3:.0f} ms"
            )
        raise BoardTimeout(
            f"no INFO reply to HELLO on {self.where} within {self.REQUEST_ATTEMPTS} x "
            f"{timeout * 1e3:.0f} ms: is the board "
            f"powered and on this bus, is the bit rate ({self.bitrate} bit/s) right, is the bus "
            "terminated?"
        )

    def _unacknowledged(self, attempts: str) -> BoardInitError:
        """The refusal of a board that answered HELLO with INFO pages but no ACK(HELLO): what came
        and why it is not taken (a 2.x board acknowledges first, docs/protocol.md 10)."""
        got = (
            f"received {self._stray_info} INFO pages but no ACK to HELLO on {self.where} in the "
            f"last of {attempts}"
        )
        said = self._stray_version
        if said is not None and said[0] == p.PROTO_MAJOR:
            return BoardInitError(
                f"{got}: their page 0 says protocol {said[0]}.{said[1]}, yet no ACK(HELLO) "
                f"(ID 0x{p.CanId.ACK:03x}) came: does the adapter filter it out?"
            )
        version = "1.0" if said is None else f"{said[0]}.{said[1]}"
        named = "" if said is None else " (their page 0 says so)"
        return BoardInitError(
            f"{got}: a board speaking protocol {version}{named}? This host needs "
            f"{p.PROTO_MAJOR}.x, whose boards acknowledge HELLO before the pages, and takes no "
            "pages without that ACK: update the board's firmware"
        )

    def _configure(self, cfg: p.Config) -> None:
        for page in p.config_pages(cfg):
            ack = self._request(page, p.MsgType.CONFIG, page.page, 0.05)
            if ack.code != p.AckCode.OK:
                what = (
                    "COMMIT"
                    if page.page == p.CanConfigPage.COMMIT
                    else p.CanConfigPage(page.page).name
                )
                raise BoardInitError(
                    f"the board refused CONFIG page {what} ({code_name(ack.code)}): {cfg}"
                )

    def _clear_faults(self) -> tuple[int, int]:
        seq = self._next_ctl()
        ack = self._request(p.CanControl.clear_fault(seq), p.MsgType.CLEAR_FAULT, seq, 0.05)
        if ack.code == p.AckCode.OK:
            self._faults_hi = 0
        return ack.code, self._last_faults

    def _zero(self, mask: int) -> int:
        seq = self._next_ctl()
        return self._request(p.CanControl.zero(seq, mask), p.MsgType.ZERO, seq, 0.05).code

    def _send_force(self, force_mn: int, answers: int, enable: bool) -> int:
        self._cmd_seq = (self._cmd_seq + 1) & 0xFF
        self._answered[self._cmd_seq] = answers & 0xFF
        self._send_frame(p.CanForceCommand(force_mn, self._cmd_seq, answers & 0xFF, enable))
        self._note_command(self._cmd_seq)
        return self._cmd_seq

    def _send_estop(self) -> None:
        self._send_frame(p.CanEstop())

    def _continue_after(self, cmd_seq: int) -> None:
        self._cmd_seq = cmd_seq & 0xFF

    def link_stats(self) -> dict[str, Any]:
        """Link counters (see :meth:`LinkBoard.link_stats`) plus the CAN ones (unpaired telemetry,
        ...)."""
        out = super().link_stats()
        out.update(self._can_counters)
        out["telemetry_unpaired"] = self._pairer.unpaired
        return out


def create_board(cfg: RigConfig, port: str | None = None) -> CanBoard:
    """The CAN board of ``cfg`` (HAL entry point): ``port`` overrides ``board.can_channel``."""
    b = cfg.board
    kwargs = {"sleep_after_open": b.slcan_sleep_after_open_s} if b.can_interface == "slcan" else {}
    return CanBoard(
        cfg, b.can_interface, port if port is not None else b.can_channel, b.can_bitrate, kwargs
    )
