"""One CAN layout in three places: the DBC (firmware_bridge/ecp210.dbc), the signal table of
docs/protocol.md section 7, and the firmware's own packers (core/proto_can.c, called through
ctypes). Each is derived independently here and checked against the others bit for bit."""

from __future__ import annotations

import ctypes
import re
import struct
from pathlib import Path

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.fwcore import load_library

REPO = Path(__file__).resolve().parent.parent
DBC = REPO / "firmware_bridge" / "ecp210.dbc"
SPEC = REPO / "docs" / "protocol.md"

Layout = dict[
    tuple[str, int | None, str], tuple[int, int, bool, bool]
]  # (frame, mux, signal) -> (start, length, signed, float)


@pytest.fixture(scope="module")
def db() -> cantools.database.can.Database:
    return cantools.database.load_file(str(DBC))


def spec_layout() -> Layout:
    """The signal table of docs/protocol.md section 7, as (start bit, length, signed, float) per
    signal."""
    text = SPEC.read_text()
    section = text[text.index("## 7. CAN mapping") : text.index("### Frame budget")]
    rows = re.findall(
        r"^\| (\w+) \|\s*(\d*)\s*\| (\d+)(?:-(\d+))? \| (\w+) \| (\w+) \|", section, flags=re.M
    )
    out: Layout = {}
    for frame, mux, lo, hi, signal, typ in rows:
        if frame == "frame":
            continue
        start, end = int(lo), int(hi or lo)
        m = re.fullmatch(r"([uif])(\d+)|bit", typ)
        assert m is not None, f"unknown type {typ!r} in the spec table"
        kind, width = (m.group(1), int(m.group(2))) if m.group(1) else ("u", 1)
        assert width == end - start + 1, f"{frame}.{signal}: bits {lo}-{hi} but type {typ}"
        # a float is signed
        out[(frame, int(mux) if mux else None, signal)] = (
            start,
            width,
            kind in "if",
            kind == "f",
        )
    return out


def dbc_layout(db: cantools.database.can.Database) -> Layout:
    out: Layout = {}
    for m in db.messages:
        for s in m.signals:
            assert s.byte_order == "little_endian", s.name
            muxes: list[int | None] = list(s.multiplexer_ids) if s.multiplexer_ids else [None]
            for mux in muxes:
                out[(m.name, mux, s.name)] = (s.start, s.length, s.is_signed, s.is_float)
    return out


def test_spec_table_and_dbc_agree(db: cantools.database.can.Database) -> None:
    spec, dbc = spec_layout(), dbc_layout(db)
    assert len(spec) > 50  # the table was found and read
    assert spec == dbc


def test_spec_frame_table_matches_dbc_ids_and_lengths(db: cantools.database.can.Database) -> None:
    text = SPEC.read_text()
    section = text[text.index("## 7. CAN mapping") : text.index("Signals (bits counted")]
    rows = re.findall(
        r"^\| 0x([0-9A-F]{3}) \| (\w+) \| (host→board|board→host) \| (\d) \|", section, flags=re.M
    )
    spec = {
        name: (int(ident, 16), int(dlc), "HOST" if d == "host→board" else "BOARD")
        for ident, name, d, dlc in rows
    }
    assert spec == {m.name: (m.frame_id, m.length, m.senders[0]) for m in db.messages}


# ---- the firmware's packers through ctypes ---------------------------------------------------


class _Frame(ctypes.Structure):
    _fields_ = [("id", ctypes.c_uint16), ("dlc", ctypes.c_uint8), ("data", ctypes.c_uint8 * 8)]


class _Telemetry(ctypes.Structure):
    _fields_ = [
        ("time_us", ctypes.c_uint32),
        ("enc", ctypes.c_int32 * 2),
        ("force_mn", ctypes.c_int32),
        ("status", ctypes.c_uint16),
        ("faults", ctypes.c_uint16),
        ("cmd_seq", ctypes.c_uint16),
        ("cmd_lag", ctypes.c_uint8),
        ("inputs", ctypes.c_uint8),
        ("rx_bad", ctypes.c_uint16),
    ]


class _ForceCommand(ctypes.Structure):
    _fields_ = [
        ("force_mn", ctypes.c_int32),
        ("answers", ctypes.c_uint16),
        ("flags", ctypes.c_uint8),
    ]


class _HelloReply(ctypes.Structure):
    _fields_ = [
        (n, ctypes.c_uint8)
        for n in ("proto_major", "proto_minor", "fw_major", "fw_minor", "fw_patch", "dac_bits")
    ] + [
        ("caps", ctypes.c_uint16),
        ("sample_period_us", ctypes.c_uint32),
        ("counts_per_m", ctypes.c_float * 2),
        ("force_limit_max_mn", ctypes.c_int32),
        ("force_limit_mn", ctypes.c_int32),
        ("dac_full_scale_mn", ctypes.c_int32),
        ("watchdog_min_us", ctypes.c_uint32),
        ("watchdog_max_us", ctypes.c_uint32),
        ("watchdog_us", ctypes.c_uint32),
    ]


@pytest.fixture(scope="module")
def fw() -> ctypes.CDLL:
    return load_library()


def _data(f: _Frame) -> bytes:
    return bytes(f.data[: f.dlc])


def _decode(db: cantools.database.can.Database, f: _Frame) -> dict[str, float]:
    msg = db.get_message_by_frame_id(f.id)
    assert f.dlc == msg.length
    return dict(msg.decode(_data(f), decode_choices=False, scaling=False))


u8, u16 = st.integers(0, 0xFF), st.integers(0, 0xFFFF)


@settings(max_examples=200, deadline=None)
@given(
    time_us=st.integers(0, 2**32 - 1),
    enc=st.tuples(st.integers(-(2**23) + 1, 2**23 - 1), st.integers(-(2**23) + 1, 2**23 - 1)),
    force=st.integers(-32767, 32767),
    status=u16,
    faults=u16,
    cmd_seq=u16,
    seq=u8,
)
def test_firmware_telemetry_decodes_with_the_dbc(
    db,
    fw,
    time_us: int,
    enc: tuple[int, int],
    force: int,
    status: int,
    faults: int,
    cmd_seq: int,
    seq: int,
) -> None:
    t = _Telemetry(time_us, (ctypes.c_int32 * 2)(*enc), force, status, faults, cmd_seq, 1, 0, 0)
    a, b = _Frame(), _Frame()
    fw.ecp_can_pack_telem(ctypes.byref(t), ctypes.c_uint8(seq), ctypes.byref(a), ctypes.byref(b))
    assert _decode(db, a) == {"enc1": enc[0], "enc2": enc[1], "cmd_seq": cmd_seq & 0xFF, "seq": seq}
    assert _decode(db, b) == {
        "time_us": time_us & 0xFFFFFF,
        "status": status & 0xFF,
        "faults": faults & 0xFF,
        "force": force,
        "seq": seq,
    }


@settings(max_examples=200, deadline=None)
@given(faults=u16, new=u16, sample=u8, kind=u8, code=u8, ref=u8, reason=u8)
def test_firmware_fault_ack_estop_decode_with_the_dbc(
    db, fw, faults: int, new: int, sample: int, kind: int, code: int, ref: int, reason: int
) -> None:
    f = _Frame()
    fw.ecp_can_pack_fault(
        ctypes.c_uint16(faults), ctypes.c_uint16(new), ctypes.c_uint8(sample), ctypes.byref(f)
    )
    assert _decode(db, f) == {"faults": faults, "new_faults": new, "sample": sample}
    fw.ecp_can_pack_ack(
        ctypes.c_uint8(kind), ctypes.c_uint8(code), ctypes.c_uint8(ref), ctypes.byref(f)
    )
    assert _decode(db, f) == {"kind": kind, "code": code, "ref": ref}
    fw.ecp_can_pack_estop(ctypes.c_uint8(reason), ctypes.byref(f))
    assert _decode(db, f) == {"reason": reason}


_INFO = {
    0: ("proto_major", "proto_minor", "fw_major", "fw_minor"),
    1: ("fw_patch", "dac_bits", "caps"),
    2: ("sample_period_us",),
    3: ("counts_per_m1",),
    4: ("counts_per_m2",),
    5: ("force_limit_max",),
    6: ("force_limit",),
    7: ("dac_full_scale",),
    8: ("watchdog_min_us",),
    9: ("watchdog_max_us",),
    10: ("watchdog_us",),
}


@settings(max_examples=100, deadline=None)
@given(
    v8=st.lists(u8, min_size=6, max_size=6),
    caps=u16,
    u32s=st.lists(st.integers(0, 2**32 - 1), min_size=4, max_size=4),
    i32s=st.lists(st.integers(-(2**31), 2**31 - 1), min_size=3, max_size=3),
    cpm=st.lists(
        st.floats(width=32, allow_nan=False, allow_infinity=False), min_size=2, max_size=2
    ),
)
def test_firmware_info_pages_decode_with_the_dbc(
    db, fw, v8: list[int], caps: int, u32s: list[int], i32s: list[int], cpm: list[float]
) -> None:
    r = _HelloReply(*v8, caps, u32s[0], (ctypes.c_float * 2)(*cpm), *i32s, *u32s[1:])
    expected = {
        "proto_major": v8[0],
        "proto_minor": v8[1],
        "fw_major": v8[2],
        "fw_minor": v8[3],
        "fw_patch": v8[4],
        "dac_bits": v8[5],
        "caps": caps,
        "sample_period_us": u32s[0],
        "counts_per_m1": cpm[0],
        "counts_per_m2": cpm[1],
        "force_limit_max": i32s[0],
        "force_limit": i32s[1],
        "dac_full_scale": i32s[2],
        "watchdog_min_us": u32s[1],
        "watchdog_max_us": u32s[2],
        "watchdog_us": u32s[3],
    }
    f = _Frame()
    for page, names in _INFO.items():
        assert fw.ecp_can_pack_info(ctypes.byref(r), ctypes.c_uint8(page), ctypes.byref(f)) == 0
        got = _decode(db, f)
        assert got.pop("page") == page
        assert got == {n: expected[n] for n in names}


@settings(max_examples=200, deadline=None)
@given(
    force=st.integers(-32767, 32767),
    seq=u8,
    answers=u8,
    enable=st.booleans(),
    reserved=st.integers(0, 127),
)
def test_dbc_force_cmd_unpacked_by_the_firmware(
    db, fw, force: int, seq: int, answers: int, enable: bool, reserved: int
) -> None:
    data = db.get_message_by_name("FORCE_CMD").encode(
        {
            "force": force,
            "seq": seq,
            "answers": answers,
            "enable": int(enable),
            "flags_reserved": reserved,
        },
        scaling=False,
        strict=False,
    )
    f = _Frame(0x100, len(data), (ctypes.c_uint8 * 8)(*data))
    m, s = _ForceCommand(), ctypes.c_uint8()
    rc = fw.ecp_can_unpack_force_cmd(ctypes.byref(f), ctypes.byref(m), ctypes.byref(s))
    # bits 1-7 of the flags byte: the firmware refuses the frame, as the DBC and the spec say
    if reserved:
        assert rc == -1
        return
    assert rc == 0 and (m.force_mn, s.value, m.answers, m.flags) == (
        force,
        seq,
        answers,
        int(enable),
    )


@settings(max_examples=300, deadline=None)
@given(page=st.integers(0, 8), value=st.integers(0, 2**32 - 1))
def test_dbc_config_pages_unpacked_by_the_firmware(db, fw, page: int, value: int) -> None:
    """Every page the DBC can encode, with any 32-bit value: the firmware takes exactly the values
    within the DBC signal's range (the spec's rule) and flags the others so that the board NACKs
    them."""
    msg = db.get_message_by_name("CONFIG")
    sig = next(s for s in msg.signals if s.multiplexer_ids and page in s.multiplexer_ids)
    raw = struct.unpack("<i", struct.pack("<I", value))[0] if sig.is_signed else value
    data = bytes((page,)) + struct.pack("<I", value)
    assert msg.decode(data, decode_choices=False, scaling=False)[sig.name] == raw
    f = _Frame(0x300, 5, (ctypes.c_uint8 * 8)(*data))
    got_page, got_value = ctypes.c_uint8(), ctypes.c_uint32()
    rc = fw.ecp_can_unpack_config(ctypes.byref(f), ctypes.byref(got_page), ctypes.byref(got_value))
    lo, hi = _dbc_range(sig)
    fits = sig.name in _CHECKED_AT_COMMIT or lo <= raw * sig.scale <= hi
    assert (got_page.value, got_value.value) == (page, value)
    assert rc == (0 if fits else 1), (sig.name, value)


def _dbc_range(sig: cantools.database.can.Signal) -> tuple[float, float]:
    """The signal's [minimum, maximum]; cantools reads the DBC's [0|0] ("must be 0") as no range at
    all."""
    if sig.minimum is None and sig.maximum is None:
        return 0.0, 0.0
    assert sig.minimum is not None and sig.maximum is not None
    return sig.minimum, sig.maximum


# Pages whose every 32-bit value fits the field: the board judges them against its rules at COMMIT
# (NACK BAD_VALUE), so their DBC ranges state those rules, not field limits.
_CHECKED_AT_COMMIT = {
    "watchdog_us",
    "force_limit",
    "travel_min1",
    "travel_max1",
    "travel_min2",
    "travel_max2",
}


@settings(max_examples=200, deadline=None)
@given(op=st.integers(1, 3), seq=u8, arg=u16)
def test_dbc_control_unpacked_by_the_firmware(db, fw, op: int, seq: int, arg: int) -> None:
    data = bytes((op, seq)) + struct.pack("<H", arg)
    decoded = db.get_message_by_name("CONTROL").decode(data, decode_choices=False, scaling=False)
    assert (decoded["op"], decoded["seq"]) == (op, seq)
    f = _Frame(0x200, 4, (ctypes.c_uint8 * 8)(*data))
    o, s, a = ctypes.c_uint8(), ctypes.c_uint8(), ctypes.c_uint16()
    rc = fw.ecp_can_unpack_control(
        ctypes.byref(f), ctypes.byref(o), ctypes.byref(s), ctypes.byref(a)
    )
    assert (o.value, s.value, a.value) == (op, seq, arg)
    zero_ok = op != 3 or (decoded["zero_mask"] <= 3 and arg >> 8 == 0)
    assert rc == (0 if zero_ok else 1)
