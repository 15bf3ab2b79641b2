"""Fault injection for the virtual rig: dropped, corrupted, delayed and duplicated frames.

A :class:`FrameFaults` sits in one direction of a link (board -> host or host -> board) and passes
each frame through the current :class:`FaultSettings`: dropped with probability ``drop``, corrupted
with ``corrupt`` (by the link's own corruption function, see below), duplicated with ``duplicate``,
and held back ``delay_ms`` with probability ``delay_prob``. A serial line and a CAN adapter deliver
in order, so a delayed frame holds back every frame after it (first in, first out): a delay is a
pause of the link, not a reordering.

Corruption per link (what a real fault looks like there):

- serial: one random bit of the encoded frame flipped (line noise); the CRC-32C catches it;
- SLCAN, adapter -> host: one character of the ASCII line replaced by a non-hex letter (noise on the
  adapter's serial side); the host's slcan parser fails on it;
- CAN frames: the frame arrives one byte short (a wrong DLC, as from a faulty node); CAN's own
  CRC-15 means a bit error on the bus never delivers altered data, it is retransmitted. Such a frame
  is CRC-valid, so the host fails closed on it (docs/protocol.md 1.1) and the board refuses it.
"""

from __future__ import annotations

import random
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from typing import Any, Generic, TypeVar

T = TypeVar("T")

DIRECTIONS = ("to-host", "to-board", "both")

__all__ = [
    "DIRECTIONS",
    "FaultSettings",
    "FrameFaults",
    "flip_bit",
    "garble_slcan_line",
    "truncate_can",
]


@dataclass
class FaultSettings:
    """Probabilities (0..1) per frame and the delay; ``direction`` selects the link directions
    affected."""

    drop: float = 0.0
    corrupt: float = 0.0
    duplicate: float = 0.0
    delay_prob: float = 0.0
    delay_ms: float = 0.0
    direction: str = "to-host"

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError for a probability outside 0..1, a negative delay or an unknown
        direction."""
        for name in ("drop", "corrupt", "duplicate", "delay_prob"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be a probability in 0..1, got {v}")
        if not self.delay_ms >= 0.0:
            raise ValueError(f"delay_ms must be >= 0, got {self.delay_ms}")
        if self.direction not in DIRECTIONS:
            raise ValueError(
                f"direction must be one of {', '.join(DIRECTIONS)}, got {self.direction!r}"
            )

    def applies(self, direction: str) -> bool:
        """Whether frames going ``direction`` ("to-host" / "to-board") are affected."""
        return self.direction in (direction, "both")

    def update(self, **changes: Any) -> None:
        """Change some settings (validated; nothing changes when a value is refused)."""
        trial = FaultSettings(**{**asdict(self), **changes})
        for f in fields(self):
            setattr(self, f.name, getattr(trial, f.name))

    def as_dict(self) -> dict[str, Any]:
        """The settings as a dict (for events)."""
        return asdict(self)


class FrameFaults(Generic[T]):
    """One direction's fault injector: :meth:`push` a frame, send what :meth:`due` returns.

    ``corrupt(frame, rng)`` makes the corrupted version of a frame for this link.
    """

    def __init__(
        self,
        settings: FaultSettings,
        direction: str,
        corrupt: Callable[[T, random.Random], T],
        rng: random.Random,
    ) -> None:
        self.settings = settings
        self.direction = direction
        self._corrupt = corrupt
        self._rng = rng
        self._held: deque[tuple[float, T]] = deque()
        self.counters = {"frames": 0, "dropped": 0, "corrupted": 0, "duplicated": 0, "delayed": 0}

    def push(self, frame: T, now: float) -> list[T]:
        """Pass ``frame`` (sent at ``now``, s) through the faults; returns the frames to send now,
        in order."""
        c = self.counters
        c["frames"] += 1
        s = self.settings
        if s.applies(self.direction):
            rng = self._rng
            if s.drop and rng.random() < s.drop:
                c["dropped"] += 1
                return self.due(now)
            if s.corrupt and rng.random() < s.corrupt:
                c["corrupted"] += 1
                frame = self._corrupt(frame, rng)
            copies = 1
            if s.duplicate and rng.random() < s.duplicate:
                c["duplicated"] += 1
                copies = 2
            release = now
            if s.delay_prob and s.delay_ms and rng.random() < s.delay_prob:
                c["delayed"] += 1
                release = now + s.delay_ms / 1e3
            if self._held:
                release = max(release, self._held[-1][0])
            for _ in range(copies):
                self._held.append((release, frame))
        else:
            self._held.append((max(now, self._held[-1][0]) if self._held else now, frame))
        return self.due(now)

    def due(self, now: float) -> list[T]:
        """The held frames whose time has come (first in, first out)."""
        held = self._held
        out: list[T] = []
        while held and held[0][0] <= now:
            out.append(held.popleft()[1])
        return out

    def next_due(self) -> float | None:
        """When the oldest held frame is due (None: nothing held)."""
        return self._held[0][0] if self._held else None

    def clear(self) -> None:
        """Forget held frames (the link went away)."""
        self._held.clear()


def flip_bit(frame: bytes, rng: random.Random) -> bytes:
    """A serial frame with one random bit flipped, the trailing 0x00 delimiter kept."""
    body = bytearray(frame[:-1] if frame.endswith(b"\x00") else frame)
    if not body:
        return frame
    i = rng.randrange(len(body))
    body[i] ^= 1 << rng.randrange(8)
    return bytes(body) + (b"\x00" if frame.endswith(b"\x00") else b"")


_GARBLE = b"GHIJKLMNOPQSUVWXYZghijklmnopqsuvwyz"  # neither hex digits nor SLCAN command letters


def garble_slcan_line(line: bytes, rng: random.Random) -> bytes:
    """An SLCAN line (``tIIIL..\\r``) with one character after the command letter replaced by a
    non-hex letter."""
    if len(line) < 3:
        return line
    i = rng.randrange(1, len(line) - 1)
    out = bytearray(line)
    out[i] = _GARBLE[rng.randrange(len(_GARBLE))]
    return bytes(out)


def truncate_can(frame: tuple[int, bytes], rng: random.Random) -> tuple[int, bytes]:
    """A CAN frame one data byte short (a wrong DLC); an empty frame gains a byte instead."""
    arb, data = frame
    return (arb, data[:-1]) if data else (arb, bytes((rng.randrange(256),)))
