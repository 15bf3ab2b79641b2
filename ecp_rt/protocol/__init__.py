"""Host side of the ECP-210 interface-board wire protocol, version 2.0 (spec: ``docs/protocol.md``).

Pure Python (``struct`` only), no I/O: the serial and CAN backends move the bytes, this package
turns them into typed messages and back. Its modules mirror the firmware's ``core/``: ``crc``,
``cobs``, ``messages`` (``proto.h``), ``serial`` (the frames of ``proto.c``), ``can``
(``proto_can.c``); every public name is re-exported here. It is the same protocol as the board
firmware's core (``firmware_bridge/core``), and ``tests/test_fwcore.py`` cross-checks the two byte
for byte.

Serial link
    ``wire = COBS(header | payload | crc32c) 0x00`` with ``header = type u8 | 0 u8 | seq u16``,
    little-endian, CRC-32C (Castagnoli; check value ``0xE3069283``) over header and payload.
    :func:`encode_frame` builds a wire frame, :func:`decode_frame` checks one block, and
    :class:`FrameDecoder` is the streaming receiver: it resynchronises on every 0x00, drops and
    counts bad frames, and never raises.

CAN link
    Classic frames at 1 Mbit/s, signals as in ``firmware_bridge/ecp210.dbc``: :func:`can_encode`
    and :func:`can_decode` for single frames, :class:`CanTelemetryPairer` to join the two
    telemetry frames of one sample, :func:`config_pages` and :class:`InfoAssembler` for the
    multiplexed CONFIG and INFO frames.

Units on the wire are integers: force in millinewtons, positions in encoder counts, time in
microseconds. :meth:`ForceCommand.from_newtons` is the one place where a float force in N becomes
a wire value, and it refuses NaN and infinities.

Errors: every malformed input raises :class:`ProtocolError` (a ``ValueError``), whose ``reason``
names the check that failed; :class:`FrameDecoder` counts these instead of raising.
"""

from __future__ import annotations

from ecp_rt.protocol.can import (
    CanAck,
    CanConfig,
    CanConfigPage,
    CanControl,
    CanEstop,
    CanFault,
    CanForceCommand,
    CanId,
    CanInfo,
    CanInfoPage,
    CanMessage,
    CanOp,
    CanSample,
    CanTelemetryA,
    CanTelemetryB,
    CanTelemetryPairer,
    InfoAssembler,
    can_decode,
    can_encode,
    config_pages,
    info_pages,
)
from ecp_rt.protocol.cobs import cobs_decode, cobs_encode
from ecp_rt.protocol.crc import CRC32C_CHECK, crc32c
from ecp_rt.protocol.errors import ProtocolError
from ecp_rt.protocol.messages import (
    CAPS_KNOWN,
    DISABLING_FAULTS,
    FAULT_KNOWN,
    INPUT_KNOWN,
    MAX_PAYLOAD,
    PROTO_MAJOR,
    PROTO_MINOR,
    STATUS_KNOWN,
    WARNING_FAULTS,
    Ack,
    AckCode,
    Caps,
    ClearFault,
    Config,
    Estop,
    Fault,
    FaultReport,
    ForceCommand,
    Hello,
    HelloReply,
    Input,
    Message,
    MsgType,
    Nack,
    Status,
    Telemetry,
    Zero,
    undefined_bits,
)
from ecp_rt.protocol.serial import (
    CRC_LEN,
    CRC_VALID_REJECTS,
    HEADER_LEN,
    MAX_ENCODED,
    MAX_RAW,
    MAX_WIRE,
    DecoderStats,
    Frame,
    FrameDecoder,
    decode_frame,
    encode_frame,
    iter_frames,
)

__all__ = [
    "CAPS_KNOWN",
    "CRC32C_CHECK",
    "CRC_LEN",
    "CRC_VALID_REJECTS",
    "DISABLING_FAULTS",
    "FAULT_KNOWN",
    "HEADER_LEN",
    "INPUT_KNOWN",
    "MAX_ENCODED",
    "MAX_PAYLOAD",
    "MAX_RAW",
    "MAX_WIRE",
    "PROTO_MAJOR",
    "PROTO_MINOR",
    "STATUS_KNOWN",
    "WARNING_FAULTS",
    "Ack",
    "AckCode",
    "CanAck",
    "CanConfig",
    "CanConfigPage",
    "CanControl",
    "CanEstop",
    "CanFault",
    "CanForceCommand",
    "CanId",
    "CanInfo",
    "CanInfoPage",
    "CanMessage",
    "CanOp",
    "CanSample",
    "CanTelemetryA",
    "CanTelemetryB",
    "CanTelemetryPairer",
    "Caps",
    "ClearFault",
    "Config",
    "DecoderStats",
    "Estop",
    "Fault",
    "FaultReport",
    "ForceCommand",
    "Frame",
    "FrameDecoder",
    "Hello",
    "HelloReply",
    "InfoAssembler",
    "Input",
    "Message",
    "MsgType",
    "Nack",
    "ProtocolError",
    "Status",
    "Telemetry",
    "Zero",
    "can_decode",
    "can_encode",
    "cobs_decode",
    "cobs_encode",
    "config_pages",
    "crc32c",
    "decode_frame",
    "encode_frame",
    "info_pages",
    "iter_frames",
    "undefined_bits",
]
