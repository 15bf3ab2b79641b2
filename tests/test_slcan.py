"""ecp-rt's SLCAN bus (ecp_rt.hal.slcan): the strict line parser, noise on the adapter's serial
side, and a run over the virtual rig's SLCAN adapter that goes on through noise bytes, counting
them."""

from __future__ import annotations

import os
import tty
from collections.abc import Iterator

import pytest
from hil_support import Rig

from ecp_rt.config import load_config
from ecp_rt.hal import can as cb
from ecp_rt.hal.board import Status
from ecp_rt.hal.slcan import SlcanBus, SlcanLineError, parse_line

CFG = load_config()
# the noise test's board: a watchdog and link timeout that ride over a loaded machine's stalls
# (their own timing has tests of their own)
RIDES_OVER_STALLS = CFG.with_overrides(
    {"board": {"watchdog_timeout_s": 0.5, "link_timeout_s": 0.25}}, "rides over stalls"
)


def test_parse_line_accepts_exactly_the_slcan_grammar() -> None:
    m = parse_line(b"t18080001020304050607\r")
    assert m is not None and (m.arbitration_id, bytes(m.data), m.dlc) == (0x180, bytes(range(8)), 8)
    m = parse_line(b"t1003C409071234\r")  # DLC 3 and a 4-digit time stamp
    assert m is not None and bytes(m.data) == bytes.fromhex("C40907")
    m = parse_line(b"T000001FF2ABCD\r")
    assert (
        m is not None
        and m.is_extended_id
        and m.arbitration_id == 0x1FF
        and bytes(m.data) == b"\xab\xcd"
    )
    m = parse_line(b"r1004\r")
    assert m is not None and m.is_remote_frame and m.dlc == 4
    for reply in (b"\r", b"z\r", b"Z\r", b"V1013\r", b"NECP0\r", b"F00\r"):
        assert parse_line(reply) is None, reply
    with pytest.raises(SlcanLineError) as refused:
        parse_line(b"\a")
    assert refused.value.refused
    for bad in (
        b"\x85t1808000102030405\r",
        b"t18\x8580001020304050607\r",
        b"t1809\r",
        b"t18080001\r",
        b"t1G00\r",
        b"x1800\r",
        b"t1800 \r",
        b"t1802ABC\r",
    ):
        with pytest.raises(SlcanLineError) as e:
            parse_line(bad)
        assert not e.value.refused, bad


@pytest.fixture
def adapter() -> Iterator[tuple[int, SlcanBus]]:
    """An SlcanBus on a pseudo-terminal whose far end (the fd returned) plays the adapter."""
    master, slave = os.openpty()
    tty.setraw(slave)
    bus = SlcanBus(os.ttyname(slave), bitrate=1_000_000, sleep_after_open=0)
    os.read(master, 4096)  # the bus's set-up commands (C, S8, O)
    try:
        yield master, bus
    finally:
        bus.shutdown()
        os.close(master)
        os.close(slave)


def test_a_noise_byte_costs_one_line_not_the_link(adapter: tuple[int, SlcanBus]) -> None:
    """python-can 4.6.1 raises CanOperationError on a byte >= 0x80 and never recovers; this bus
    drops one line."""
    master, bus = adapter
    frame = b"t18080001020304050607\r"
    os.write(master, frame + b"\x85" + frame + b"t18\xff80001020304050607\r" + frame)
    got: list[object] = []
    for _ in range(5):
        try:
            got.append(bus.recv(0.5))
        except SlcanLineError as e:
            got.append(e)
    kinds = [type(g).__name__ for g in got]
    assert kinds == ["Message", "SlcanLineError", "SlcanLineError", "Message", "NoneType"], got
    assert bus.lines_dropped == 2


def test_recv_does_not_block_beyond_its_timeout(adapter: tuple[int, SlcanBus]) -> None:
    """recv(0) with nothing on the line returns None (python-can's own waits its 1 ms serial timeout
    per byte)."""
    master, bus = adapter
    assert bus.recv(0.0) is None
    os.write(master, b"t280484090000\r")
    m = bus.recv(0.5)
    assert (
        m is not None and m.arbitration_id == 0x280 and bytes(m.data) == bytes.fromhex("84090000")
    )


def test_garbage_without_a_line_end_is_dropped(adapter: tuple[int, SlcanBus]) -> None:
    master, bus = adapter
    os.write(master, b"A" * 100)
    with pytest.raises(SlcanLineError, match="100 bytes without a line end"):
        bus.recv(0.5)
    os.write(master, b"AA\rt1800\r")
    with pytest.raises(SlcanLineError, match="not an SLCAN line"):
        bus.recv(0.5)  # the rest of that garbage line
    m = bus.recv(0.5)
    assert m is not None and m.arbitration_id == 0x180 and m.dlc == 0


@pytest.mark.hardware_like
def test_run_goes_on_through_noise_bytes_on_the_slcan_line() -> None:
    """Noise bytes on the adapter's serial side while the driver runs at 1 kHz: counted, the frames
    they hit dropped, every sample in order and fault-free, the amplifier on to the end."""
    with Rig("--transport", "slcan", "--realtime", "20") as rig:
        board = cb.CanBoard(
            RIDES_OVER_STALLS, "slcan", rig.path, 1_000_000, bus_kwargs={"sleep_after_open": 0}
        )
        board.open()
        board.enable()
        samples = []
        for i in range(1500):
            if i in (300, 600, 900):
                rig.send("noise 85" if i != 600 else "noise ff00fe")
            s = board.read_sample(0.5)
            assert s is not None
            samples.append(s)
            board.write_force(0.2)
        stats = board.link_stats()
        board.close()
        rig.wait_for("disable", 5)
    assert stats["bad_adapter"] >= 3 and stats["dead"] is None and stats["link_fault"] is None
    assert (
        not any(s.status & Status.faults() for s in samples) and samples[-1].status & Status.ENABLED
    )
    seqs = [s.seq for s in samples]
    assert seqs == sorted(set(seqs))
    # at most the frames the noise landed in
    assert stats["samples_lost"] <= 3 + stats["telemetry_unpaired"]
    assert [e["ok"] for e in rig.events if e["event"] == "control"] == [True, True, True]
