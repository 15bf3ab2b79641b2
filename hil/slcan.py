"""An SLCAN (Lawicel ASCII) CAN adapter, as its serial side looks to the host.

The virtual rig puts this on a pseudo-terminal so that python-can's ``slcan`` interface (or any
SLCAN tool) talks to the board's CAN side exactly as to a USB-CAN adapter. Commands end in ``\\r``;
the adapter answers ``\\r`` (OK) or BEL (``\\a``, error):

=========================  =====================================================================
``Sn``                      bit rate n = 0..8 (10k, 20k, 50k, 100k, 125k, 250k, 500k, 800k, 1M);
closed only ``sxxyy``                   BTR0/BTR1 bit timing (accepted as a custom rate); closed
only ``O`` / ``L`` / ``C``       open / open listen-only / close the channel ``tiiiLdd..``
send a standard frame (id 3 hex, DLC 0..8, data); answered ``z\\r`` ``TiiiiiiiiLdd..``          send
an extended frame; answered ``Z\\r`` ``riiiL`` / ``RiiiiiiiiL``  remote frames; answered ``z\\r`` /
``Z\\r`` ``V`` / ``v`` / ``N``       versions ``V1013``, ``v0113``, serial number ``NECP0`` ``F``
status flags ``F00`` ``Zn``                      time stamps off/on (4 hex digits of ms, mod 60000,
after each frame) ``Mxxxxxxxx`` ``mxxxxxxxx`` acceptance code / mask (accepted, no filtering)
=========================  =====================================================================

Frames from the bus are delivered as ``tiiiLdd..\\r`` while the channel is open. A channel opened at
another bit rate than the bus's exchanges nothing (as on a real bus, where it would only see error
frames).
"""

from __future__ import annotations

import time

__all__ = ["BITRATES", "SlcanAdapter"]

BITRATES = {
    0: 10_000,
    1: 20_000,
    2: 50_000,
    3: 100_000,
    4: 125_000,
    5: 250_000,
    6: 500_000,
    7: 800_000,
    8: 1_000_000,
}
_OK = b"\r"
_BEL = b"\a"
_HEX = set(b"0123456789abcdefABCDEF")
_MAX_LINE = 64


def _is_hex(b: bytes) -> bool:
    return bool(b) and all(c in _HEX for c in b)


class SlcanAdapter:
    """The adapter's state machine. :meth:`feed` takes host bytes; :meth:`encode` formats a bus
    frame for the host.

    Args:
        bus_bitrate: the bus's bit rate; a channel opened at another rate exchanges no frames.
    """

    def __init__(self, bus_bitrate: int = 1_000_000) -> None:
        self.bus_bitrate = bus_bitrate
        self.bitrate: int | None = None
        self.is_open = False
        self.listen_only = False
        self.timestamps = False
        self._line = bytearray()
        self._t0 = time.monotonic()
        self.counters = {
            "commands": 0,
            "errors": 0,
            "frames_sent": 0,
            "frames_delivered": 0,
            "not_delivered": 0,
        }

    @property
    def exchanging(self) -> bool:
        """Open (not listen-only for sending) at the bus's bit rate."""
        return self.is_open and self.bitrate == self.bus_bitrate

    def feed(self, data: bytes) -> tuple[bytes, list[tuple[int, bytes]]]:
        """Host bytes in; returns (the adapter's answers, standard frames to put on the bus as (id,
        data))."""
        replies = bytearray()
        frames: list[tuple[int, bytes]] = []
        for byte in data:
            if byte in (0x0D, 0x0A):
                if byte == 0x0A and not self._line:
                    continue  # a CR LF line ending
                line = bytes(self._line)
                self._line.clear()
                replies += self._command(line, frames)
            elif len(self._line) >= _MAX_LINE:
                self._line.clear()
                self.counters["errors"] += 1
                replies += _BEL
            else:
                self._line.append(byte)
        return bytes(replies), frames

    def encode(self, arbitration_id: int, data: bytes) -> bytes | None:
        """The line for a frame from the bus, or None when the channel does not receive it."""
        if not self.exchanging:
            self.counters["not_delivered"] += 1
            return None
        self.counters["frames_delivered"] += 1
        line = b"t%03X%d%s" % (arbitration_id & 0x7FF, len(data), data.hex().upper().encode())
        if self.timestamps:
            line += b"%04X" % (int((time.monotonic() - self._t0) * 1000) % 60000)
        return line + _OK

    def _error(self) -> bytes:
        self.counters["errors"] += 1
        return _BEL

    def _command(self, line: bytes, frames: list[tuple[int, bytes]]) -> bytes:
        self.counters["commands"] += 1
        if not line:
            return _OK
        cmd, arg = line[:1], line[1:]
        if cmd in b"tTrR":
            return self._transmit(cmd, arg, frames)
        if cmd == b"S":
            if self.is_open or len(arg) != 1 or not arg.isdigit() or int(arg) not in BITRATES:
                return self._error()
            self.bitrate = BITRATES[int(arg)]
            return _OK
        if cmd == b"s":
            if self.is_open or len(arg) != 4 or not _is_hex(arg):
                return self._error()
            # a custom timing: never the bus's rate as far as we model it
            self.bitrate = -int(arg, 16)
            return _OK
        if cmd in (b"O", b"L"):
            if self.is_open or arg or self.bitrate is None:
                return self._error()
            self.is_open, self.listen_only = True, cmd == b"L"
            return _OK
        if cmd == b"C":
            if not self.is_open or arg:
                return self._error()
            self.is_open = False
            return _OK
        if cmd == b"V" and not arg:
            return b"V1013" + _OK
        if cmd == b"v" and not arg:
            return b"v0113" + _OK
        if cmd == b"N" and not arg:
            return b"NECP0" + _OK
        if cmd == b"F" and not arg:
            return b"F00" + _OK if self.is_open else self._error()
        if cmd == b"Z" and arg in (b"0", b"1"):
            if self.is_open:
                return self._error()
            self.timestamps = arg == b"1"
            return _OK
        if cmd in (b"M", b"m") and len(arg) == 8 and _is_hex(arg):
            return _OK
        return self._error()

    def _transmit(self, cmd: bytes, arg: bytes, frames: list[tuple[int, bytes]]) -> bytes:
        extended = cmd in (b"T", b"R")
        n_id = 8 if extended else 3
        if not self.is_open or self.listen_only or len(arg) < n_id + 1:
            return self._error()
        ident, dlc_c, data_hex = arg[:n_id], arg[n_id : n_id + 1], arg[n_id + 1 :]
        if not _is_hex(ident) or not dlc_c.isdigit() or int(dlc_c) > 8:
            return self._error()
        arb, dlc = int(ident, 16), int(dlc_c)
        if arb > (0x1FFFFFFF if extended else 0x7FF):
            return self._error()
        remote = cmd in (b"r", b"R")
        if remote:
            if data_hex:
                return self._error()
        elif len(data_hex) != 2 * dlc or (dlc and not _is_hex(data_hex)):
            return self._error()
        self.counters["frames_sent"] += 1
        if not extended and not remote:
            if self.exchanging:
                frames.append((arb, bytes.fromhex(data_hex.decode())))
            else:
                self.counters["not_delivered"] += 1
        return (b"Z" if extended else b"z") + _OK
