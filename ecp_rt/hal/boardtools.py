"""Board utilities run outside the control loop: ``ecp-rt status`` and ``ecp-rt zero``.

``status`` opens the board (the amplifier stays disabled), reports what it is and what it reads
(versions, sample rate, counts, positions, status bits) and, with ``--watch``, keeps reporting:
the way to check, before the first closed-loop run, that each encoder counts up when its cart is
moved by hand toward +, that the limit switches and the e-stop show up, and that nothing is latched.

``zero`` makes the carts' present positions the encoder origin. The board counts from power-up or
from its last ZERO; the travel limits (``safety.travel_*``) and the set point (``setpoint.qdo``,
and qdi from it) are positions relative to that origin. The lab procedure: put the carts at their
reference positions by hand, amplifier off, then run this once before ``ecp-rt run``. The board
keeps the origin until it is reset or powered down.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from ecp_rt.config import RigConfig
from ecp_rt.hal.board import (
    ZERO_BOTH,
    ZERO_CART1,
    ZERO_CART2,
    Board,
    BoardInfo,
    BoardOperationError,
    BoardSample,
    BoardTimeout,
    Status,
    make_board,
)

CARTS = {"1": ZERO_CART1, "2": ZERO_CART2, "both": ZERO_BOTH}


@dataclass
class ZeroResult:
    """Counts of both carts just before and just after the ZERO, and where the board is."""

    board: str
    carts: str
    counts_before: tuple[int, int]
    counts_after: tuple[int, int]
    positions_after_m: tuple[float, float]

    def as_dict(self) -> dict[str, object]:
        """JSON-ready."""
        return dict(self.__dict__)


def _sample(board: Board, what: str) -> BoardSample:
    s = board.read_sample(0.5)
    if s is None:
        raise BoardTimeout(f"no sample from the board {what} within 0.5 s")
    return s


def zero_encoders(
    cfg: RigConfig, backend: str, port: str | None, carts: str = "both"
) -> ZeroResult:
    """Open the board (amplifier stays disabled), ZERO the selected carts, confirm on a fresh
    sample, close."""
    if carts not in CARTS:
        raise ValueError(f"carts must be one of {', '.join(CARTS)}, got {carts!r}")
    board = make_board(backend, cfg, port)
    info = board.open()
    try:
        before = _sample(board, "before the ZERO")
        board.zero_encoders(CARTS[carts])
        after = _sample(board, "after the ZERO")
    finally:
        board.close()
    mask = CARTS[carts]
    for i, bit in enumerate((ZERO_CART1, ZERO_CART2)):
        # a cart may move by a count or so between the ZERO and the sample (vibration, a hand on it)
        if mask & bit and abs(after.counts[i]) > 2:
            raise BoardOperationError(
                f"cart {i + 1} reads {after.counts[i]} counts right after the ZERO (expected about "
                "0): "
                "was it moving? Hold the carts still and zero again"
            )
    return ZeroResult(
        info.name, carts, before.counts, after.counts, board.units.counts_to_m(after.counts)
    )


@dataclass
class BoardReport:
    """What the board reads at one sample, in SI units, with its status bits by name."""

    board: str
    protocol_version: str
    firmware_version: str
    sample_rate_hz: float
    seq: int
    t_board_s: float
    counts: tuple[int, int]
    positions_m: tuple[float, float]
    applied_force_n: float
    status: list[str]

    def as_dict(self) -> dict[str, object]:
        """JSON-ready."""
        return dict(self.__dict__)


def status_names(bits: int) -> list[str]:
    """The names of the :class:`~ecp_rt.hal.board.Status` bits set in ``bits``."""
    return [flag.name for flag in Status if bits & flag and flag.name]


def _report(info: BoardInfo, board: Board, s: BoardSample) -> BoardReport:
    return BoardReport(
        info.name,
        info.protocol_version,
        info.firmware_version,
        info.sample_rate_hz,
        s.seq,
        s.t_board_s,
        s.counts,
        board.units.counts_to_m(s.counts),
        s.applied_force_n,
        status_names(s.status),
    )


def board_status(
    cfg: RigConfig,
    backend: str,
    port: str | None,
    *,
    watch_s: float = 0.0,
    every_s: float = 0.1,
    on_report: Callable[[BoardReport], None] | None = None,
) -> BoardReport:
    """Open the board (amplifier disabled), report its first sample and, for ``watch_s`` seconds of
    board time (``math.inf``: until Ctrl-C), one sample every ``every_s``; close. Returns the last
    report.

    Every sample is read (none is left to queue up); ``on_report`` gets each report as it is made.
    """
    report = on_report or (lambda r: None)
    board = make_board(backend, cfg, port)
    info = board.open()
    last: BoardReport | None = None
    try:
        first = _sample(board, "after opening it")
        last = _report(info, board, first)
        report(last)
        # on the board's sample count, not its float time: reports exactly every_n samples apart
        every_n = max(1, round(every_s * info.sample_rate_hz))
        end = first.seq + watch_s * info.sample_rate_hz
        due = first.seq + every_n
        while watch_s > 0:
            s = _sample(board, "while watching")
            if s.seq >= end:
                break
            if s.seq >= due:
                due += every_n * ((s.seq - due) // every_n + 1)
                last = _report(info, board, s)
                report(last)
    except KeyboardInterrupt:
        if last is None:
            raise
        # else the normal end of an open-ended --watch
    finally:
        board.close()
    return last
