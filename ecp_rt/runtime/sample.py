"""The sample record: one control-loop tick as the loop fills it, and where the loop sends it.

The loop builds a :class:`Sample` per tick and hands it to a :class:`SampleLog`; the run log
(:mod:`ecp_rt.log.writer`) encodes it with :mod:`ecp_rt.log.schema`. Times, positions, states and
forces are float64, so a replay sees the exact logged values.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol, Union

if TYPE_CHECKING:
    from numpy.typing import NDArray

__all__ = ["FloatVector", "IntVector", "Sample", "SampleLog"]

FloatVector = Union[Sequence[float], "NDArray[Any]"]
IntVector = Union[Sequence[int], "NDArray[Any]"]


class Sample(NamedTuple):
    """One control-loop tick, filled by the loop and handed to :meth:`McapLogger.log_sample`.

    The logger keeps a reference until its writer thread has packed the sample (a few ms later):
    pass tuples, or arrays that the loop does not modify in place afterwards (``xi.copy()``).
    Samples read back from a log hold tuples.
    """

    t_host_s: float
    """Host monotonic time of the tick [s]."""
    t_board_s: float
    """Board sample clock [s]."""
    seq: int
    """Board sequence number (logged modulo 2**32)."""
    counts: IntVector
    """Encoder counts of cart 1 and cart 2 (2 values)."""
    q_m: FloatVector
    """Measured positions of cart 1 and cart 2 [m] (2 values)."""
    r_m: FloatVector
    """Set points of cart 1 and cart 2 at this tick [m] (2 values; NaN where the controller sets
    none). The log also holds the errors ``q_m - r_m`` (``e_m``), computed when it is written."""
    xi: FloatVector
    """Filter state x1..x5 (5 values)."""
    tau_d_n: float
    """Regulator force tau_d [N]."""
    u_n: float
    """Attenuator force u [N]."""
    tau_cmd_n: float
    """Commanded force tau_d + u [N]."""
    tau_n: float
    """Saturated force sent to the board [N]."""
    lateness_us: float
    """Lateness of the tick against its deadline [us]."""
    compute_us: float
    """Compute time of the tick [us]."""
    status: int
    """Board status bits."""

    @property
    def e_m(self) -> tuple[float, float]:
        """Measured errors ``q_m - r_m`` of cart 1 and cart 2 [m]."""
        return (self.q_m[0] - self.r_m[0], self.q_m[1] - self.r_m[1])


class SampleLog(Protocol):
    """Where the loop sends its samples and events (:class:`ecp_rt.log.writer.McapLogger` is one):
    the loop depends on this, not on the log's file format."""

    def log_sample(self, sample: Sample) -> None:
        """Queue one sample; never blocks."""

    def log_event(
        self, kind: str, detail: Mapping[str, Any] | None = None, t_host_s: float | None = None
    ) -> None:
        """Queue one event."""

    @property
    def written(self) -> int:
        """Samples written so far."""

    @property
    def error(self) -> BaseException | None:
        """The error that stopped writing, if any."""
