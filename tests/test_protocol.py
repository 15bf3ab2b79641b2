"""Host-side protocol (ecp_rt.protocol): CRC, COBS, message round trips, corruption, fuzzing."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ecp_rt import protocol as p

REPO = Path(__file__).resolve().parent.parent


def test_crc32c_check_value_and_incremental() -> None:
    assert p.crc32c(b"123456789") == p.CRC32C_CHECK == 0xE3069283
    assert p.crc32c(b"") == 0
    assert p.crc32c(b"56789", p.crc32c(b"1234")) == 0xE3069283
    assert p.crc32c(bytes(32)) == 0x8A9136AA  # RFC 3720 B.4
    assert p.crc32c(b"\xff" * 32) == 0x62A8AB43


@pytest.mark.parametrize(
    "data, encoded",
    [
        (b"", b"\x01"),
        (b"\x00", b"\x01\x01"),
        (b"\x00\x00", b"\x01\x01\x01"),
        (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
        (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255))),  # 254-byte run: no trailing code
        (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255))),
        (bytes(range(1, 256)), b"\xff" + bytes(range(1, 255)) + b"\x02\xff"),  # 255-byte run
    ],
)
def test_cobs_vectors(data: bytes, encoded: bytes) -> None:
    assert p.cobs_encode(data) == encoded
    assert p.cobs_decode(encoded) == data


@pytest.mark.parametrize("bad", [b"", b"\x00", b"\x03\x11\x00", b"\x05\x11\x22"])
def test_cobs_decode_rejects(bad: bytes) -> None:
    with pytest.raises(p.ProtocolError) as exc:
        p.cobs_decode(bad)
    assert exc.value.reason == "cobs"


@given(st.binary(max_size=700))
def test_cobs_roundtrip(data: bytes) -> None:
    enc = p.cobs_encode(data)
    assert 0 not in enc
    assert len(enc) <= len(data) + len(data) // 254 + 1
    assert p.cobs_decode(enc) == data


REPLY = p.HelloReply(
    1,
    0,
    (1, 2, 3),
    12,
    int(p.Caps.SERIAL | p.Caps.CAN),
    1000,
    (226600.0, 2266.5),
    15000,
    10000,
    20000,
    3000,
    1_000_000,
    20000,
)

MESSAGES: list[p.Message] = [
    p.Hello(),
    p.ForceCommand(-2500, 65535, True),
    p.ForceCommand(2**31 - 1, 0, False),
    p.Config(50000, 5000, (-10, -20), (10, 20), True, 0),
    p.ClearFault(int(p.Fault.WATCHDOG)),
    p.Estop(),
    p.Zero(1),
    REPLY,
    p.Telemetry(
        2**32 - 1,
        (-(2**31), 2**31 - 1),
        -10000,
        int(p.Status.ENABLED | p.Status.CONFIGURED),
        int(p.Fault.ENC_RANGE),
        7,
        1,
        int(p.Input.LSW2_POS),
        65535,
    ),
    p.FaultReport(123, 3, 1, 0x80, 9),
    p.Ack(p.MsgType.CONFIG, 77),
    p.Nack(p.MsgType.CONFIG, 78, p.AckCode.BUSY),
]


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_frame_roundtrip(msg: p.Message) -> None:
    wire = p.encode_frame(msg, 0xBEEF)
    assert wire.endswith(b"\x00") and 0 not in wire[:-1]
    assert len(wire) <= p.MAX_WIRE
    frame = p.decode_frame(wire[:-1])
    assert frame == p.Frame(0xBEEF, msg)
    assert type(frame.message) is type(msg)
    dec = p.FrameDecoder()
    assert dec.feed(p.encode_frame(msg, 1, leading_delimiter=True)) == [p.Frame(1, msg)]
    assert dec.stats.empty == 1


def test_payload_layouts_are_documented_sizes() -> None:
    sizes = {type(m): len(m.pack()) for m in MESSAGES}
    assert sizes[p.Hello] == 4 and sizes[p.ForceCommand] == 8 and sizes[p.Config] == 28
    assert sizes[p.HelloReply] == 44 and sizes[p.Telemetry] == 28 and sizes[p.FaultReport] == 12
    assert (
        sizes[p.Ack] == 4
        and sizes[p.Estop] == 0
        and sizes[p.ClearFault] == 4
        and sizes[p.Zero] == 4
    )
    # a known frame, byte for byte (also asserted against the C core in test_fwcore)
    assert (
        p.encode_frame(p.ForceCommand(2500, 7, True), 42).hex()
        == "0202022a03c4090102070201055c830ea100"
    )


def test_the_spec_names_the_version_the_code_speaks() -> None:
    """docs/protocol.md's title and HELLO table give the version the host sends and the firmware
    answers with (firmware_bridge/core/proto.h), not an older one."""
    spec = (REPO / "docs" / "protocol.md").read_text()
    header = (REPO / "firmware_bridge" / "core" / "proto.h").read_text()
    fw = {k: int(v) for k, v in re.findall(r"#define ECP_PROTO_(MAJOR|MINOR) (\d+)u", header)}
    assert fw == {"MAJOR": p.PROTO_MAJOR, "MINOR": p.PROTO_MINOR}
    assert spec.startswith(
        f"# ECP-210 interface board: wire protocol {p.PROTO_MAJOR}.{p.PROTO_MINOR}\n"
    )
    hello = spec[spec.index("### HELLO (0x01)") : spec.index("### HELLO_REPLY")]
    rows = dict(re.findall(r"^\| \d+ \| u8 \| (proto_major|proto_minor) \| (\d+) \|", hello, re.M))
    assert rows == {"proto_major": str(p.PROTO_MAJOR), "proto_minor": str(p.PROTO_MINOR)}
    assert p.Hello().pack()[:2] == bytes((p.PROTO_MAJOR, p.PROTO_MINOR))


def test_force_from_newtons() -> None:
    assert p.ForceCommand.from_newtons(1.2344).force_mn == 1234
    assert p.ForceCommand.from_newtons(-0.0006).force_mn == -1
    assert p.ForceCommand.from_newtons(-2.5, 3, False) == p.ForceCommand(-2500, 3, False)
    assert p.ForceCommand.from_newtons(1e12).force_mn == 2**31 - 1
    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(p.ProtocolError):
            p.ForceCommand.from_newtons(bad)
    with pytest.raises(p.ProtocolError):
        p.ForceCommand(2**31, 0, True).pack()


def _raw_frame(mtype: int, seq: int, payload: bytes, *, rsv: int = 0) -> bytes:
    body = struct.pack("<BBH", mtype, rsv, seq) + payload
    return p.cobs_encode(body + struct.pack("<I", p.crc32c(body)))


@pytest.mark.parametrize(
    "block, reason",
    [
        (_raw_frame(0x42, 1, b"abcd"), "type"),
        (_raw_frame(p.MsgType.FORCE_COMMAND, 1, bytes(7)), "length"),
        # undefined flag
        (
            _raw_frame(p.MsgType.FORCE_COMMAND, 1, bytes(6) + b"\x02\x00"),
            "length",
        ),
        (_raw_frame(p.MsgType.TELEMETRY, 1, bytes(26) + b"\x01\x00"), "length"),  # reserved field
        (_raw_frame(p.MsgType.HELLO, 1, b"\x01\x00\x00\x00", rsv=1), "header"),
        (p.cobs_encode(b"\x01\x02\x03"), "short"),
        (b"\x11" * 60, "oversize"),
    ],
)
def test_decode_frame_rejects_with_reason(block: bytes, reason: str) -> None:
    with pytest.raises(p.ProtocolError) as exc:
        p.decode_frame(block)
    assert exc.value.reason == reason


def test_every_single_bit_flip_and_truncation_is_rejected() -> None:
    wire = p.encode_frame(p.ForceCommand(5000, 1, True), 9)
    block = wire[:-1]
    for bit in range(len(block) * 8):
        bad = bytearray(block)
        bad[bit // 8] ^= 1 << (bit % 8)
        dec = p.FrameDecoder()
        assert dec.feed(bytes(bad) + b"\x00") == []
        assert dec.stats.bad >= 1
    for k in range(1, len(block)):
        with pytest.raises(p.ProtocolError):
            p.decode_frame(block[:k])


def test_decoder_resynchronises_and_counts() -> None:
    good = p.encode_frame(p.Hello(), 1)
    stream = b"\x31\x32\x00" + b"\x55" * 100 + b"\x00\x00\x00" + good + good[:5] + b"\x00" + good
    dec = p.FrameDecoder()
    frames = []
    for i in range(0, len(stream), 7):  # arbitrary chunking
        frames += dec.feed(stream[i : i + 7])
    assert frames == [p.Frame(1, p.Hello())] * 2
    assert dec.stats.frames == 2
    # "12" and the half frame are broken COBS, the 100-byte run is oversize, two empty blocks
    assert dec.stats.by_reason == {"cobs": 2, "oversize": 1}
    assert dec.stats.bad == 3 and dec.stats.empty == 2


@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.binary(max_size=120), max_size=20))
def test_fuzz_random_bytes_never_raise_and_never_yield_garbage(chunks: list[bytes]) -> None:
    dec = p.FrameDecoder()
    for chunk in chunks:
        for frame in dec.feed(chunk):  # FrameDecoder never raises
            # anything yielded is a frame that re-encodes to a valid block
            assert p.decode_frame(p.encode_frame(frame.message, frame.seq)[:-1]) == frame
    for chunk in chunks:
        try:
            p.decode_frame(chunk)
        except p.ProtocolError:
            pass  # the only exception decode_frame may raise


@settings(max_examples=300)
@given(
    st.lists(st.sampled_from(MESSAGES), min_size=1, max_size=8),
    st.data(),
)
def test_fuzz_corrupted_frames_are_never_accepted(
    msgs: list[p.Message], data: st.DataObject
) -> None:
    """Valid frames interleaved with corrupted copies: exactly the valid ones come out, in order."""
    stream = bytearray()
    expected = []
    for i, msg in enumerate(msgs):
        wire = bytearray(p.encode_frame(msg, i, leading_delimiter=True))
        if data.draw(st.booleans(), label="corrupt"):
            n = data.draw(st.integers(1, 4), label="changes")
            original = bytes(wire)
            for _ in range(n):
                at = data.draw(st.integers(1, len(wire) - 2), label="at")
                wire[at] = data.draw(st.integers(0, 255), label="value")
            if bytes(wire) == original:
                expected.append(p.Frame(i, msg))
        else:
            expected.append(p.Frame(i, msg))
        stream += wire
    dec = p.FrameDecoder()
    got = dec.feed(bytes(stream))
    assert got == expected


# ---- CAN -----------------------------------------------------------------------------------


CAN_MESSAGES: list[p.CanMessage] = [
    p.CanEstop(),
    p.CanFault(3, 1, 200),
    p.CanForceCommand(-12345, 7, 6, True),
    p.CanTelemetryA(-8388607, 8388607, 5, 250),
    p.CanTelemetryB(0xFFFFFF, 0xA5, 0x21, -10000, 250),
    p.CanControl.hello(1),
    p.CanControl.clear_fault(2, 0x1F),
    p.CanControl.zero(3, 2),
    p.CanAck(p.MsgType.CONFIG, p.AckCode.OK, 4),
    p.CanConfig(p.CanConfigPage.TRAVEL_MIN1, (-5000) & 0xFFFFFFFF),
    *p.info_pages(REPLY),
]


@pytest.mark.parametrize("msg", CAN_MESSAGES, ids=lambda m: type(m).__name__)
def test_can_roundtrip(msg: p.CanMessage) -> None:
    can_id, data = p.can_encode(msg)
    assert len(data) <= 8
    assert p.can_decode(can_id, data) == msg


def test_can_saturation_pairing_and_info() -> None:
    _, data = p.can_encode(p.CanTelemetryA(10**8, -(10**8), 0, 1))
    assert p.can_decode(p.CanId.TELEM_A, data) == p.CanTelemetryA(8388607, -8388607, 0, 1)
    pairer = p.CanTelemetryPairer()
    a = p.CanTelemetryA(1, 2, 3, 9)
    b = p.CanTelemetryB(100, 1, 0, 500, 9)
    assert pairer.feed(a) is None
    assert pairer.feed(b) == p.CanSample(9, (1, 2), 3, 100, 1, 0, 500)
    assert pairer.feed(p.CanTelemetryB(100, 1, 0, 500, 10)) is None and pairer.unpaired == 1
    asm = p.InfoAssembler()
    results = [asm.feed(i) for i in p.info_pages(REPLY)]
    assert results[:-1] == [None] * 10 and results[-1] == REPLY
    pages = p.config_pages(p.Config(travel_min=(-5, -6)))
    assert pages[-1] == p.CanConfig(p.CanConfigPage.COMMIT, 0) and len(pages) == 9


@pytest.mark.parametrize(
    "can_id, data",
    [
        (0x123, b""),
        (p.CanId.FORCE_CMD, bytes(4)),
        (p.CanId.FORCE_CMD, bytes(4) + b"\x02"),
        (p.CanId.CONTROL, b"\x09\x00\x00\x00"),
        (p.CanId.CONFIG, b"\x09" + bytes(4)),
        (p.CanId.INFO, b"\x0b" + bytes(4)),
        (p.CanId.TELEM_A, bytes(7)),
    ],
)
def test_can_decode_rejects(can_id: int, data: bytes) -> None:
    with pytest.raises(p.ProtocolError):
        p.can_decode(can_id, data)


@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_can_fuzz_only_protocol_error(can_id: int, data: bytes) -> None:
    try:
        msg = p.can_decode(can_id, data)
    except p.ProtocolError:
        return
    assert p.can_encode(msg) == (can_id, data) or can_id == p.CanId.ESTOP
