"""python-can's ``slcan`` interface, with its serial side made non-blocking and robust to line
noise.

python-can 4.6.1 (the newest release) reads an SLCAN adapter one byte per system call, each read
blocking up to its 1 ms serial timeout, and decodes every line as UTF-8 inside its error check. On
a 1 kHz link that costs the loop up to a period per poll (about half of the force commands then
land a tick late), and one byte >= 0x80 on the line (noise) raises ``CanOperationError`` and leaves
the undecodable bytes in its buffer, so every later read fails too: the link is dead.
:class:`SlcanBus` keeps python-can's bus (open, bit rate, send, shutdown) and replaces its receive
side:

- bulk reads of whatever the port holds, as python-can's own unreleased fix does (upstream pull
  request 2028, in python-can's main branch, not in 4.6.1);
- no blocking beyond the caller's timeout: ``recv(0)`` returns at once (``select`` on the port);
- a strict parser: a line is a frame only if it matches the SLCAN grammar exactly (``tIIIL`` plus
  2L hex digits, an optional 4-digit time stamp); any other line, undecodable bytes included, is
  dropped whole and reported as :class:`SlcanLineError` (a ``ValueError``), which the CAN driver
  counts as a bad frame. A noise byte therefore costs the one line it lands in, never the link.

Remove the bulk-read part when python-can releases it; the non-blocking poll and the strict parser
are this project's.
"""

from __future__ import annotations

import re
import select
import time
from typing import Any

import can
from can.interfaces.slcan import slcanBus

__all__ = ["SlcanBus", "SlcanLineError", "parse_line"]

_MAX_LINE = 64  # longer than any SLCAN line of a classic frame (extended, 8 bytes, time stamp: 31)
_FRAME = re.compile(rb"^(?:t([0-9A-Fa-f]{3})|T([0-9A-Fa-f]{8}))([0-8])([0-9A-Fa-f]*)\r$")
_REMOTE = re.compile(rb"^(?:r([0-9A-Fa-f]{3})|R([0-9A-Fa-f]{8}))([0-8])([0-9A-Fa-f]{4})?\r$")
_REPLIES = re.compile(rb"^(?:[zZ]?|[Vv][0-9A-Fa-f]{4}|N[0-9A-Za-z]{4}|F[0-9A-Fa-f]{2})\r$")


class SlcanLineError(ValueError):
    """A line from the adapter that is not a valid SLCAN line (``refused``: the adapter answered
    BEL)."""

    def __init__(self, message: str, *, refused: bool = False) -> None:
        super().__init__(message)
        self.refused = refused


def parse_line(line: bytes) -> can.Message | None:
    """The frame of one SLCAN line (ending in CR); None for an adapter reply. Raises
    :class:`SlcanLineError`."""
    if line == b"\a":
        raise SlcanLineError("the adapter answered BEL (a command was refused)", refused=True)
    m = _FRAME.match(line)
    if m is not None:
        std, ext, dlc_c, rest = m.groups()
        dlc = int(dlc_c)
        if len(rest) not in (2 * dlc, 2 * dlc + 4):  # data, and an optional time stamp
            raise SlcanLineError(
                f"SLCAN frame line with {len(rest)} hex digits for DLC {dlc}: {line!r}"
            )
        return can.Message(
            arbitration_id=int(std or ext, 16),
            is_extended_id=ext is not None,
            dlc=dlc,
            data=bytes.fromhex(rest[: 2 * dlc].decode()),
            timestamp=time.time(),
        )
    m = _REMOTE.match(line)
    if m is not None:
        std, ext, dlc_c, _ = m.groups()
        return can.Message(
            arbitration_id=int(std or ext, 16),
            is_extended_id=ext is not None,
            dlc=int(dlc_c),
            is_remote_frame=True,
            timestamp=time.time(),
        )
    if _REPLIES.match(line):
        return None
    raise SlcanLineError(f"not an SLCAN line: {line[:_MAX_LINE]!r}")


class SlcanBus(slcanBus):
    """python-can's ``slcan`` bus with the receive side of the module docstring; the same
    arguments."""

    def __init__(self, channel: str, **kwargs: Any) -> None:
        kwargs["timeout"] = 0  # the serial port never blocks; waiting is select's job
        super().__init__(channel, **kwargs)
        try:
            self._fd: int | None = self.serialPortOrig.fileno()
        except Exception:
            self._fd = None
        self.lines_dropped = 0

    def _fill(self, deadline: float | None) -> bool:
        """Read what the port holds, waiting until ``deadline`` (None: forever) for the first
        byte."""
        port = self.serialPortOrig
        while True:
            waiting = port.in_waiting
            if waiting:
                self._buffer.extend(port.read(waiting))
                return True
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0.0:
                return False
            if self._fd is not None:
                select.select([self._fd], [], [], left)
            else:
                time.sleep(min(0.0005, left) if left is not None else 0.0005)

    def _take_line(self) -> bytes | None:
        """The next complete line (with its CR or BEL) from the buffer, or None."""
        buf = self._buffer
        for i, byte in enumerate(buf):
            if byte in (0x0D, 0x07):
                line = bytes(buf[: i + 1])
                del buf[: i + 1]
                return line
        if len(buf) > _MAX_LINE:  # no terminator for far too long: garbage
            junk = bytes(buf)
            buf.clear()
            self.lines_dropped += 1
            raise SlcanLineError(f"{len(junk)} bytes without a line end from the adapter")
        return None

    def _read(self, timeout: float | None) -> str | None:
        """One line as text (python-can's own queries use this), without blocking beyond
        ``timeout``."""
        line = self._read_line(timeout)
        return None if line is None else line.decode("ascii", errors="replace")

    def _read_line(self, timeout: float | None) -> bytes | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            line = self._take_line()
            if line is not None:
                return line
            try:
                if not self._fill(deadline):
                    return None
            except (OSError, ValueError, TypeError) as e:
                raise can.CanOperationError(f"Could not read from serial device: {e}") from e

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            line = self._read_line(left)
            if line is None:
                return None, False
            try:
                msg = parse_line(line)
            except SlcanLineError:
                self.lines_dropped += 1
                raise
            if msg is not None:
                return msg, False
            if deadline is not None and time.monotonic() >= deadline:
                return None, False
