"""The C firmware core (through hil.fwcore) against the Python protocol (ecp_rt.protocol).

Frames made by one side are accepted by the other, byte for byte; the watchdog trips in the C core
when commands stop and needs an explicit re-enable; force and travel limits apply.
"""

from __future__ import annotations

import ctypes
import shutil
import struct
import subprocess

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ecp_rt import protocol as p
from hil import fwcore
from hil.fwcore import FirmwareCore

PERIOD = 1000


class Rig:
    """A FirmwareCore with a host-side decoder and a clock."""

    def __init__(self, board: fwcore.BoardConfig | None = None) -> None:
        self.core = FirmwareCore(board)
        self.dec = p.FrameDecoder()
        self.now = 1_000_000
        self.raw = [0, 0]
        self.seq = 0
        self.last_tel: p.Telemetry | None = None
        self.last_tel_seq = 0

    def send(self, msg: p.Message) -> int:
        self.seq = (self.seq + 1) & 0xFFFF
        return self.core.rx_bytes(p.encode_frame(msg, self.seq))

    def command(self, force_n: float, enable: bool = True) -> int:
        return self.send(p.ForceCommand.from_newtons(force_n, self.last_tel_seq, enable))

    def tick(self, inputs: int = 0) -> list[p.Frame]:
        self.now += PERIOD
        self.core.tick(self.now, (self.raw[0], self.raw[1]), inputs)
        return self.read()

    def read(self) -> list[p.Frame]:
        frames = self.dec.feed(self.core.tx())
        for f in frames:
            if isinstance(f.message, p.Telemetry):
                self.last_tel, self.last_tel_seq = f.message, f.seq
        return frames

    def hello(self) -> p.HelloReply:
        assert self.send(p.Hello()) == 1
        (frame,) = self.read()
        assert isinstance(frame.message, p.HelloReply)
        return frame.message


def of_type(frames: list[p.Frame], cls: type) -> list:
    return [f.message for f in frames if type(f.message) is cls]


def test_c_host_suite_passes() -> None:
    """`make -C firmware_bridge test` (the C unit and stress tests) runs as part of pytest too."""
    make = shutil.which("make")
    assert make is not None, "make is required to build the firmware core"
    proc = subprocess.run(
        [make, "-s", "-C", str(fwcore._FW_DIR), "test"], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "0 failed" in proc.stdout


def test_library_layout_and_defaults() -> None:
    lib = fwcore.load_library()
    assert lib.ecpfw_board_size() == ctypes.sizeof(fwcore._CBoard)
    board = fwcore.board_defaults()
    assert board.sample_period_us == 1000 and board.counts_per_m == (226600.0, 226600.0)
    assert board.force_limit_mn == 10000 and board.watchdog_us == 20000
    with pytest.raises(ValueError):
        FirmwareCore(board.with_(dac_bits=1))


def test_crc_and_cobs_identical_to_python() -> None:
    lib = fwcore.load_library()
    data = b"123456789"
    assert lib.ecp_crc32c((ctypes.c_uint8 * 9).from_buffer_copy(data), 9) == p.CRC32C_CHECK


@settings(max_examples=200)
@given(st.binary(max_size=600))
def test_cobs_byte_exact_with_c(data: bytes) -> None:
    lib = fwcore.load_library()
    src = (ctypes.c_uint8 * max(1, len(data))).from_buffer_copy(data or b"\0")
    out = (ctypes.c_uint8 * 700)()
    n = lib.ecp_cobs_encode(src, len(data), out, 700)
    assert bytes(out[:n]) == p.cobs_encode(data)


@settings(max_examples=200)
@given(st.integers(0, 255), st.integers(0, 0xFFFF), st.binary(max_size=48))
def test_frame_encoding_byte_exact_with_c(mtype: int, seq: int, payload: bytes) -> None:
    lib = fwcore.load_library()
    src = (ctypes.c_uint8 * max(1, len(payload))).from_buffer_copy(payload or b"\0")
    out = (ctypes.c_uint8 * p.MAX_WIRE)()
    n = lib.ecp_frame_encode(mtype, seq, src, len(payload), out, p.MAX_WIRE)
    body = struct.pack("<BBH", mtype, 0, seq) + payload
    assert bytes(out[:n]) == p.cobs_encode(body + struct.pack("<I", p.crc32c(body))) + b"\x00"


def test_handshake_reply_decoded_by_python() -> None:
    rig = Rig()
    reply = rig.hello()
    b = rig.core.board
    assert (reply.proto_major, reply.proto_minor) == (p.PROTO_MAJOR, p.PROTO_MINOR)
    assert reply.sample_period_us == b.sample_period_us and reply.sample_rate_hz == 1000.0
    assert reply.counts_per_m == b.counts_per_m and reply.dac_bits == b.dac_bits
    assert (reply.watchdog_min_us, reply.watchdog_max_us, reply.watchdog_us) == (
        3000,
        1_000_000,
        20000,
    )
    assert reply.force_limit_mn == 10000 and reply.force_limit_max_mn == 15000
    assert rig.core.status & p.Status.SESSION


def test_command_telemetry_roundtrip_and_encoder_wrap() -> None:
    rig = Rig()
    rig.hello()
    rig.tick()
    assert rig.command(2.5) == 1
    rig.raw = [0xFFF0, 0x0010]  # cart 1 backwards through the 16-bit wrap
    frames = rig.tick()
    (tel,) = of_type(frames, p.Telemetry)
    assert rig.core.amp_enabled and rig.core.force_output == 2.5
    assert tel.force_mn == 2500 and tel.status & p.Status.ENABLED
    assert tel.enc == (-16, 16) and rig.core.counts == (-16, 16)
    assert tel.cmd_seq == rig.seq and tel.cmd_lag == 1
    assert tel.time_us == rig.now
    for _ in range(100):  # five wraps of the 16-bit counter forward
        rig.raw[0] = (rig.raw[0] + 3300) & 0xFFFF
        rig.command(2.5)
        rig.tick()
    assert rig.last_tel is not None and rig.last_tel.enc[0] == -16 + 100 * 3300


def test_watchdog_trips_when_commands_stop_and_needs_explicit_reenable() -> None:
    rig = Rig()
    rig.hello()
    rig.command(4.0)
    rig.tick()
    assert rig.core.amp_enabled
    frames: list[p.Frame] = []
    for _ in range(20):  # 20 ms of silence: still within the timeout
        frames += rig.tick()
    assert rig.core.amp_enabled
    frames = rig.tick()
    assert not rig.core.amp_enabled and rig.core.force_output == 0.0
    assert rig.core.faults & p.Fault.WATCHDOG
    (report,) = of_type(frames, p.FaultReport)
    assert report.new_faults == p.Fault.WATCHDOG
    assert rig.core.stats()["watchdog_trips"] == 1
    # commands alone do not re-enable
    rig.command(4.0)
    (tel,) = of_type(rig.tick(), p.Telemetry)
    assert not rig.core.amp_enabled and tel.status & p.Status.ENABLE_REFUSED and tel.force_mn == 0
    # clear, then an enabling command
    rig.send(p.ClearFault())
    assert of_type(rig.read(), p.Ack) == [p.Ack(p.MsgType.CLEAR_FAULT, rig.seq)]
    rig.tick()
    assert not rig.core.amp_enabled and rig.core.faults == 0
    rig.command(4.0)
    rig.tick()
    assert rig.core.amp_enabled and rig.core.force_output == 4.0


def test_force_clamp_and_limit_switch_in_c() -> None:
    rig = Rig()
    rig.hello()
    rig.command(25.0)
    (tel,) = of_type(rig.tick(), p.Telemetry)
    assert tel.force_mn == 10000 and tel.status & p.Status.CLAMPED
    rig.command(3.0)
    (tel,) = of_type(rig.tick(inputs=p.Input.LSW1_POS), p.Telemetry)
    assert (
        tel.force_mn == 0 and tel.status & p.Status.LIMIT_BLOCK and tel.inputs == p.Input.LSW1_POS
    )
    assert tel.faults & p.Fault.LIMIT_HIT and rig.core.amp_enabled
    rig.command(-3.0)
    (tel,) = of_type(rig.tick(inputs=p.Input.LSW1_POS), p.Telemetry)
    assert tel.force_mn == -3000  # away from the switch is allowed


def test_config_from_python_travel_limits_apply() -> None:
    rig = Rig()
    rig.hello()
    rig.send(
        p.Config(
            watchdog_us=10000,
            force_limit_mn=5000,
            travel_min=(-100, -100),
            travel_max=(100, 100),
            travel_limits=True,
            enc_jump_max=0,
        )
    )
    assert of_type(rig.read(), p.Ack) == [p.Ack(p.MsgType.CONFIG, rig.seq)]
    assert rig.core.config()["force_limit_mn"] == 5000
    rig.tick()  # the first sample after power-up is the encoders' reference
    rig.raw = [150, 0]
    rig.command(8.0)
    (tel,) = of_type(rig.tick(), p.Telemetry)
    assert tel.force_mn == 0 and tel.status & p.Status.PAST_TRAVEL
    rig.command(-8.0)
    (tel,) = of_type(rig.tick(), p.Telemetry)
    assert tel.force_mn == -5000
    rig.send(p.Config(watchdog_us=100))  # invalid, and the amplifier is enabled anyway
    (nack,) = of_type(rig.read(), p.Nack)
    assert nack.code == p.AckCode.BUSY


def test_estop_from_python() -> None:
    rig = Rig()
    rig.hello()
    rig.command(5.0)
    rig.tick()
    rig.send(p.Estop())
    assert not rig.core.amp_enabled and rig.core.force_output == 0.0
    assert rig.core.dac_code == 1 << (rig.core.board.dac_bits - 1)
    assert of_type(rig.read(), p.Ack) == [p.Ack(p.MsgType.ESTOP, rig.seq)]


def test_corrupted_python_frames_rejected_and_counted_by_c() -> None:
    rig = Rig()
    rig.hello()
    wire = p.encode_frame(p.ForceCommand(5000, 0, True), 77)
    for bit in range((len(wire) - 1) * 8):
        bad = bytearray(wire)
        bad[bit // 8] ^= 1 << (bit % 8)
        before = rig.core.stats()["rx_bad"]
        assert rig.core.rx_bytes(bytes(bad) + b"\x00") == 0
        assert rig.core.stats()["rx_bad"] > before
        rig.tick()
        assert not rig.core.amp_enabled
    assert rig.last_tel is not None and rig.last_tel.rx_bad == rig.core.stats()["rx_bad"] & 0xFFFF


HOST_TYPES = [t for t in p.MsgType if t < 0x80]


@settings(max_examples=300)
@given(
    st.lists(
        st.tuples(
            st.sampled_from([*HOST_TYPES, 7, 66, 130]),
            st.integers(0, 0xFFFF),
            st.binary(max_size=30),
            st.booleans(),
        ),
        max_size=12,
    )
)
def test_differential_validation_python_vs_c(records: list[tuple[int, int, bytes, bool]]) -> None:
    """CRC-valid frames with arbitrary types and payloads (and some corrupted): both sides agree on
    which are valid."""
    rig = Rig()
    stream = bytearray()
    py_valid = 0
    for mtype, seq, payload, corrupt in records:
        body = struct.pack("<BBH", mtype, 0, seq) + payload
        raw = bytearray(body + struct.pack("<I", p.crc32c(body)))
        if corrupt:
            raw[len(raw) // 2] ^= 0x10
        block = p.cobs_encode(bytes(raw))
        try:
            frame = p.decode_frame(block)
            py_valid += frame.message.TYPE < 0x80
        except p.ProtocolError:
            pass
        stream += b"\x00" + block + b"\x00"
    assert rig.core.rx_bytes(bytes(stream)) == py_valid
    # and everything the core transmitted in reply decodes in Python
    dec = p.FrameDecoder()
    dec.feed(rig.core.tx())
    assert dec.stats.bad == 0


def test_can_link_python_to_c_and_back() -> None:
    core = FirmwareCore()
    now = 0
    core.rx_can(*p.can_encode(p.CanControl.hello(1)))
    asm = p.InfoAssembler()
    pairer = p.CanTelemetryPairer()
    reply = None
    samples: list[p.CanSample] = []
    for _ in range(12):
        now += PERIOD
        core.tick(now, (0, 0))
        frames = core.tx_can()
        assert len(frames) <= 3  # the budget: 2 telemetry + at most 1 sporadic per sample
        for can_id, data in frames:
            msg = p.can_decode(can_id, data)
            if isinstance(msg, p.CanInfo):
                reply = asm.feed(msg) or reply
            elif isinstance(msg, (p.CanTelemetryA, p.CanTelemetryB)):
                s = pairer.feed(msg)
                if s:
                    samples.append(s)
    assert (
        reply is not None
        and reply.counts_per_m == (226600.0, 226600.0)
        and reply.watchdog_us == 20000
    )
    assert len(samples) == 12 and pairer.unpaired == 0
    # command over CAN, telemetry back
    core.rx_can(*p.can_encode(p.CanForceCommand(3000, 5, samples[-1].seq, True)))
    now += PERIOD
    core.tick(now, (100, 0xFFFF))
    got = [p.can_decode(i, d) for i, d in core.tx_can()]
    a, b = got[0], got[1]
    assert isinstance(a, p.CanTelemetryA) and isinstance(b, p.CanTelemetryB)
    assert (a.enc1, a.enc2, a.cmd_seq) == (100, -1, 5)
    assert b.force_mn == 3000 and b.status & p.Status.ENABLED and b.time_us24 == now & 0xFFFFFF
    # CONFIG pages over CAN, then stop commanding: the watchdog trips
    core.rx_can(*p.can_encode(p.CanForceCommand(0, 6, b.seq, False)))
    now += PERIOD
    core.tick(now, (100, 0xFFFF))
    for page in p.config_pages(p.Config(watchdog_us=5000, force_limit_mn=2000)):
        assert core.rx_can(*p.can_encode(page)) == 1
    assert core.config()["watchdog_us"] == 5000 and core.config()["force_limit_mn"] == 2000
    core.rx_can(*p.can_encode(p.CanForceCommand(9000, 7, 0, True)))
    now += PERIOD
    core.tick(now, (100, 0xFFFF))
    assert core.force_output == 2.0
    for _ in range(6):
        now += PERIOD
        core.tick(now, (100, 0xFFFF))
    assert not core.amp_enabled and core.faults & p.Fault.WATCHDOG
    kinds = [p.can_decode(i, d) for i, d in core.tx_can()]
    assert any(isinstance(m, p.CanFault) and m.new_faults & p.Fault.WATCHDOG for m in kinds)
