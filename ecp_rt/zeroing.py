"""``ecp-rt zero``: make the carts' present positions the encoder origin of the interface board.

The board counts from power-up or from its last ZERO; the travel limits (``safety.travel_*``) and
the set point (``setpoint.qdo``, and qdi from it) are positions relative to that origin. The lab procedure: put the
carts at their reference positions by hand, amplifier off, then run this once before ``ecp-rt run``.
The board keeps the origin until it is reset or powered down.
"""

from __future__ import annotations

from dataclasses import dataclass

from ecp_rt.config import RigConfig
from ecp_rt.hal import ZERO_BOTH, ZERO_CART1, ZERO_CART2, Board, BoardError, BoardSample, make_board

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
        raise BoardError(f"no sample from the board {what} the ZERO within 0.5 s")
    return s


def zero_encoders(cfg: RigConfig, backend: str, port: str | None, carts: str = "both") -> ZeroResult:
    """Open the board (amplifier stays disabled), ZERO the selected carts, confirm on a fresh sample, close."""
    if carts not in CARTS:
        raise ValueError(f"carts must be one of {', '.join(CARTS)}, got {carts!r}")
    board = make_board(backend, cfg, port)
    info = board.open()
    try:
        before = _sample(board, "before")
        board.zero_encoders(CARTS[carts])
        after = _sample(board, "after")
    finally:
        board.close()
    mask = CARTS[carts]
    for i, bit in enumerate((ZERO_CART1, ZERO_CART2)):
        # a cart may move by a count or so between the ZERO and the sample (vibration, a hand on it)
        if mask & bit and abs(after.counts[i]) > 2:
            raise BoardError(
                f"cart {i + 1} reads {after.counts[i]} counts right after the ZERO (expected about 0): "
                "was it moving? Hold the carts still and zero again"
            )
    return ZeroResult(info.name, carts, before.counts, after.counts, board.units.counts_to_m(after.counts))
