"""Write the fuzz target's seed corpus (firmware_bridge/tests/fuzz_seeds/): one file per scenario
the fuzzer should start from, in fuzz_rx.c's record format ([op u8][len u8][len bytes]; op % 5: 0
serial bytes, 1 a CAN frame (id u16, data), 2 a tick (time step / 20 us, encoder steps, inputs), 3 a
CRC-valid serial frame (type, payload), 4 a payload for every unpacker).

    python firmware_bridge/tests/fuzz_seeds.py     # rewrites the directory
"""

from __future__ import annotations

import struct
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent.parent))

from ecp_rt import protocol as p


def rec(op: int, data: bytes) -> bytes:
    assert len(data) <= 255
    return bytes((op, len(data))) + data


def tick(step_us: int = 1000, d1: int = 0, d2: int = 0, inputs: int = 0) -> bytes:
    return rec(2, bytes((step_us // 20, d1 & 0xFF, d2 & 0xFF, inputs)))


def serial(msg: p.Message, seq: int) -> bytes:
    return rec(0, p.encode_frame(msg, seq, leading_delimiter=True))


def can(msg: p.CanMessage) -> bytes:
    arb, data = p.can_encode(msg)
    return rec(1, struct.pack("<H", arb) + data)


def seeds() -> dict[str, bytes]:
    run = [
        serial(p.ForceCommand(1500 * (i % 3), i, True), 10 + i) + tick(d1=i % 5) for i in range(12)
    ]
    tel = p.Telemetry(1000, (5, -5), 100, 0x303, 0x80, 7, 1, 0, 0)
    return {
        "serial_enable_run_disable": b"".join(run)
        + serial(p.ForceCommand(0, 0, False), 99)
        + tick(),
        "serial_watchdog_clear_estop": b"".join(run[:3])
        + tick() * 30
        + serial(p.ClearFault(), 40)
        + serial(p.ForceCommand(800, 1, True), 41)
        + tick()
        + serial(p.Estop(), 42)
        + tick(),
        "serial_config_zero": serial(
            p.Config(50000, 5000, (-100, -100), (100, 100), True, 0xFFFF), 3
        )
        + serial(p.Zero(3), 4)
        + tick(d1=90)
        + tick(inputs=0x3),
        "can_enable_config_pages": can(p.CanForceCommand(2000, 1, 0, True))
        + tick()
        + can(p.CanForceCommand(0, 2, 1, False))
        + tick()
        + b"".join(can(c) for c in p.config_pages(p.Config()))
        + tick() * 3,
        "can_config_value_too_wide": can(p.CanConfig(p.CanConfigPage.ENC_JUMP_MAX, 0x10000))
        + can(p.CanConfig(0, 0))
        + can(p.CanConfig(p.CanConfigPage.FLAGS, 2))
        + can(p.CanControl(p.CanOp.ZERO, 5, 4))
        + tick(),
        "unpackers": rec(4, tel.pack())
        + rec(4, p.FaultReport(1, 0x1000, 0x1000, 0x80, 2).pack())
        + rec(4, p.Config().pack())
        + rec(4, p.ForceCommand(1, 2, True).pack())
        + rec(4, bytes((8,)) + struct.pack("<I", 0x10000)),
        "crc_valid_frames": rec(
            3, bytes((p.MsgType.FORCE_COMMAND,)) + p.ForceCommand(5, 1).pack()[:6] + b"\x03\x00"
        )
        + rec(3, bytes((0x7E,)) + b"\x00" * 4)
        + rec(3, bytes((p.MsgType.TELEMETRY,)) + tel.pack())
        + tick(),
    }


def main() -> None:
    out = HERE / "fuzz_seeds"
    out.mkdir(exist_ok=True)
    for old in out.iterdir():
        old.unlink()
    for name, data in seeds().items():
        (out / name).write_bytes(data)
        print(f"{out / name}: {len(data)} bytes")


if __name__ == "__main__":
    main()
