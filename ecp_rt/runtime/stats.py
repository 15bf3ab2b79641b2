"""Timing statistics of a run: :class:`LatencyHistogram` counts latencies in 1 us bins with
bounded memory for runs of any length (the loop's lateness and compute time, the virtual rig's)."""

from __future__ import annotations

import math

__all__ = ["LatencyHistogram"]


class LatencyHistogram:
    """Counts of values in 1 us bins up to ``max_us`` (larger ones in the last bin), exact maximum.

    :attr:`bins` may be incremented directly by a hot loop (then set :attr:`n` and :attr:`max`
    before reading the percentiles); :meth:`add` does all three.
    """

    def __init__(self, max_us: int = 100_000) -> None:
        self.bins = [0] * (max_us + 1)
        self.top = max_us
        self.max = 0.0
        self.n = 0

    def add(self, us: float) -> None:
        """Count one value (us)."""
        i = int(us)
        self.bins[i if 0 <= i < self.top else self.top] += 1
        self.n += 1
        if us > self.max:
            self.max = us

    def percentile(self, q: float) -> float:
        """The ``q``-quantile (0..1) to 1 us: the lower edge of the bin that holds it (NaN without
        values)."""
        if self.n == 0:
            return math.nan
        rank = max(1, math.ceil(q * self.n))
        acc = 0
        for i, c in enumerate(self.bins):
            acc += c
            if acc >= rank:
                return self.max if i == self.top else float(i)
        return self.max

    def summary(self) -> dict[str, float]:
        """``p50``, ``p99``, ``max`` in us (NaN without values)."""
        return {
            "p50": self.percentile(0.5),
            "p99": self.percentile(0.99),
            "max": self.max if self.n else math.nan,
        }
