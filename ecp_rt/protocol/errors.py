"""The protocol's error: what a malformed frame, payload or CAN message raises."""

from __future__ import annotations

from ecp_rt.errors import EcpRtError

__all__ = ["ProtocolError"]


class ProtocolError(EcpRtError, ValueError):
    """A frame, payload or CAN message that violates the protocol.

    ``reason`` is one of ``"cobs"``, ``"short"``, ``"oversize"``, ``"crc"``, ``"header"``,
    ``"type"``, ``"length"`` (wrong length or reserved bits set) or ``"value"`` (a field cannot be
    represented), matching the firmware's reject counters.
    """

    def __init__(self, message: str, *, reason: str = "value") -> None:
        super().__init__(message)
        self.reason = reason
