"""The CAN database firmware_bridge/ecp210.dbc: loads in cantools, matches ecp_rt.protocol, fits the
bus.

Bus-load rule (docs/protocol.md, "CAN bus load"): per 1 ms sample at most 4 frames: TELEM_A and
TELEM_B from the board, one host frame (FORCE_CMD or, in its place, one sporadic host frame), and at
most one sporadic board frame. Worst case with maximal bit stuffing must stay below 50 % at 1
Mbit/s.
"""

from __future__ import annotations

import math
from pathlib import Path

import cantools
import pytest

from ecp_rt import protocol as p

DBC = Path(__file__).resolve().parent.parent / "firmware_bridge" / "ecp210.dbc"
BITRATE = 1_000_000
SAMPLE_S = 1e-3


@pytest.fixture(scope="module")
def db() -> cantools.database.can.Database:
    return cantools.database.load_file(str(DBC))


def frame_bits_worst(dlc: int) -> int:
    """Classic CAN, 11-bit ID, worst-case stuffing (Davis et al. 2007): 47 + 8n + floor((34 + 8n -
    1) / 4).

    47 = SOF 1 + ID 11 + RTR 1 + IDE 1 + r0 1 + DLC 4 + CRC 15 + CRC delim 1 + ACK 2 + EOF 7 + IFS
    3; the 34 + 8n bits from SOF to the end of the CRC are subject to stuffing (one bit per 4 after
    the first).
    """
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


def test_frame_bits_formula() -> None:
    assert frame_bits_worst(8) == 135
    assert frame_bits_worst(0) == 55
    assert frame_bits_worst(5) == 105


def test_ids_and_lengths_match_protocol(db: cantools.database.can.Database) -> None:
    expected = {
        "ESTOP": (p.CanId.ESTOP, 1),
        "FAULT": (p.CanId.FAULT, 5),
        "FORCE_CMD": (p.CanId.FORCE_CMD, 5),
        "TELEM_A": (p.CanId.TELEM_A, 8),
        "TELEM_B": (p.CanId.TELEM_B, 8),
        "CONTROL": (p.CanId.CONTROL, 4),
        "ACK": (p.CanId.ACK, 3),
        "CONFIG": (p.CanId.CONFIG, 5),
        "INFO": (p.CanId.INFO, 5),
    }
    assert {m.name: (m.frame_id, m.length) for m in db.messages} == expected
    assert all(not m.is_extended_frame for m in db.messages)
    assert db.dbc.attributes["Baudrate"].value == BITRATE
    cyclic = {m.name for m in db.messages if m.cycle_time}
    assert cyclic == {"FORCE_CMD", "TELEM_A", "TELEM_B"}
    assert all(m.cycle_time == 1 for m in db.messages if m.cycle_time)


def _cantools_value(sig: cantools.database.can.Signal, raw: int | float) -> float:
    return raw if sig.is_float else raw * sig.scale + sig.offset


# One set of physical values per message (and per multiplexer value), together with the
# ecp_rt.protocol object that must produce the same bytes.
REPLY = p.HelloReply(
    1, 0, (1, 2, 3), 12, 0x0F, 884, (226600.0, 2266.5), 15000, 10000, 20000, 3000, 1_000_000, 20000
)
CASES = [
    ("ESTOP", {"reason": 7}, p.CanEstop(7)),
    ("FAULT", {"faults": 0x101, "new_faults": 1, "sample": 200}, p.CanFault(0x101, 1, 200)),
    (
        "FORCE_CMD",
        {"force": -12.345, "seq": 250, "answers": 249, "enable": 1, "flags_reserved": 0},
        p.CanForceCommand(-12345, 250, 249, True),
    ),
    (
        "TELEM_A",
        {"enc1": -8388607, "enc2": 1234567, "cmd_seq": 9, "seq": 10},
        p.CanTelemetryA(-8388607, 1234567, 9, 10),
    ),
    (
        "TELEM_B",
        {"time_us": 0xABCDEF, "status": 0x83, "faults": 0x21, "force": 9.999, "seq": 10},
        p.CanTelemetryB(0xABCDEF, 0x83, 0x21, 9999, 10),
    ),
    (
        "CONTROL",
        {"op": 1, "seq": 3, "proto_major": p.PROTO_MAJOR, "proto_minor": p.PROTO_MINOR},
        p.CanControl.hello(3),
    ),
    ("CONTROL", {"op": 2, "seq": 4, "clear_mask": 0xFFFF}, p.CanControl.clear_fault(4)),
    ("CONTROL", {"op": 3, "seq": 5, "zero_mask": 2}, p.CanControl.zero(5, 2)),
    ("ACK", {"kind": 3, "code": 2, "ref": 1}, p.CanAck(3, 2, 1)),
    ("CONFIG", {"page": 0, "commit": 0}, p.CanConfig(0, 0)),
    ("CONFIG", {"page": 1, "watchdog_us": 20000}, p.CanConfig(1, 20000)),
    ("CONFIG", {"page": 2, "force_limit": 10.0}, p.CanConfig(2, 10000)),
    ("CONFIG", {"page": 3, "travel_min1": -30000}, p.CanConfig(3, -30000 & 0xFFFFFFFF)),
    ("CONFIG", {"page": 4, "travel_max1": 30000}, p.CanConfig(4, 30000)),
    ("CONFIG", {"page": 5, "travel_min2": -1}, p.CanConfig(5, 0xFFFFFFFF)),
    ("CONFIG", {"page": 6, "travel_max2": 2**31 - 1}, p.CanConfig(6, 2**31 - 1)),
    ("CONFIG", {"page": 7, "flags": 1}, p.CanConfig(7, 1)),
    ("CONFIG", {"page": 8, "enc_jump_max": 2000}, p.CanConfig(8, 2000)),
] + [
    ("INFO", values, page)
    for values, page in zip(
        [
            {"page": 0, "proto_major": 1, "proto_minor": 0, "fw_major": 1, "fw_minor": 2},
            {"page": 1, "fw_patch": 3, "dac_bits": 12, "caps": 0x0F},
            {"page": 2, "sample_period_us": 884},
            {"page": 3, "counts_per_m1": 226600.0},
            {"page": 4, "counts_per_m2": 2266.5},
            {"page": 5, "force_limit_max": 15.0},
            {"page": 6, "force_limit": 10.0},
            {"page": 7, "dac_full_scale": 20.0},
            {"page": 8, "watchdog_min_us": 3000},
            {"page": 9, "watchdog_max_us": 1_000_000},
            {"page": 10, "watchdog_us": 20000},
        ],
        p.info_pages(REPLY),
    )
]


@pytest.mark.parametrize(
    "name, values, proto_msg", CASES, ids=[f"{c[0]}-{i}" for i, c in enumerate(CASES)]
)
def test_encode_decode_roundtrip_matches_protocol(
    db, name: str, values: dict, proto_msg: p.CanMessage
) -> None:
    msg = db.get_message_by_name(name)
    data = msg.encode(values, strict=True)
    assert len(data) == msg.length
    decoded = msg.decode(data, decode_choices=False)
    for key, v in values.items():
        assert math.isclose(decoded[key], v, rel_tol=1e-6, abs_tol=1e-9), (key, decoded[key], v)
    # the hand-written codec in ecp_rt.protocol produces the very same bytes, and reads them back
    can_id, pdata = p.can_encode(proto_msg)
    assert can_id == msg.frame_id
    assert pdata == data
    assert p.can_decode(can_id, data) == proto_msg


def test_every_message_and_mux_page_is_covered(db) -> None:
    covered = {(name, values.get("page", values.get("op"))) for name, values, _ in CASES}
    for m in db.messages:
        if m.is_multiplexed():
            mux = next(s for s in m.signals if s.is_multiplexer)
            ids = {i for s in m.signals for i in (s.multiplexer_ids or [])}
            assert {(m.name, i) for i in ids} <= covered, m.name
            assert mux.name in ("page", "op")
        else:
            assert (m.name, None) in covered, m.name


def test_bus_load_worst_case_under_half(db) -> None:
    msgs = {m.name: m for m in db.messages}
    host_frames = [m for m in db.messages if m.senders == ["HOST"]]
    board_sporadic = [m for m in db.messages if m.senders == ["BOARD"] and not m.cycle_time]
    telemetry = [msgs["TELEM_A"], msgs["TELEM_B"]]
    # per sample: 2 telemetry frames + 1 host frame (FORCE_CMD or a sporadic one in its place)
    # + 1 board sporadic
    per_sample = len(telemetry) + 1 + 1
    assert per_sample <= 4
    cyclic_bits = sum(frame_bits_worst(m.length) for m in telemetry) + frame_bits_worst(
        msgs["FORCE_CMD"].length
    )
    worst_bits = (
        sum(frame_bits_worst(m.length) for m in telemetry)
        + max(frame_bits_worst(m.length) for m in host_frames)
        + max(frame_bits_worst(m.length) for m in board_sporadic)
    )
    cyclic_load = cyclic_bits / (BITRATE * SAMPLE_S)
    worst_load = worst_bits / (BITRATE * SAMPLE_S)
    assert cyclic_bits == 135 + 135 + 105  # 37.5 %
    assert worst_bits == 135 + 135 + 105 + 105  # 48.0 %
    assert cyclic_load < 0.40
    assert worst_load < 0.50
