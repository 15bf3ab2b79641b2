"""Progress of long work on stderr, on a terminal or not: a bar redrawn at most ten times a second
on a terminal; elsewhere (a pipe, a log, systemd's journal) a plain line every few seconds, so a
command that runs for minutes is never silent."""

from __future__ import annotations

import sys
import time
from typing import IO

LINE_INTERVAL_S = 5.0  # off a terminal: a line this often
BAR_INTERVAL_S = 0.1  # on a terminal: a redraw at most this often


class Progress:
    """Counts ``total`` items of work named ``label`` (``"runs"``), with failures."""

    def __init__(
        self,
        total: int,
        label: str = "runs",
        stream: IO[str] | None = None,
        interval_s: float | None = None,
    ) -> None:
        self.total, self.label, self.done, self.failed = total, label, 0, 0
        self.stream = stream if stream is not None else sys.stderr
        self.terminal = self.stream.isatty()
        self.interval_s = (
            interval_s
            if interval_s is not None
            else (BAR_INTERVAL_S if self.terminal else LINE_INTERVAL_S)
        )
        self._t0 = time.monotonic()
        self._last = self._t0

    def advance(self, failed: bool = False) -> None:
        """Count one finished item; show the progress when it is time."""
        self.done += 1
        self.failed += failed
        now = time.monotonic()
        if now - self._last >= self.interval_s or self.done == self.total:
            self._last = now
            self._show(now)

    def _show(self, now: float) -> None:
        rate = self.done / max(now - self._t0, 1e-9)
        eta = (self.total - self.done) / rate if rate > 0 else 0.0
        text = (
            f"{self.done}/{self.total} {self.label}, {self.failed} failed, "
            f"{rate:.1f} {self.label}/s, ETA {eta:.0f} s"
        )
        if self.terminal:
            filled = round(30 * self.done / max(self.total, 1))
            self.stream.write(f"\r[{'#' * filled}{'.' * (30 - filled)}] {text} ")
        else:
            self.stream.write(f"progress: {text}\n")
        self.stream.flush()

    def end(self) -> None:
        """Finish the bar's line (a terminal)."""
        if self.terminal and self.done:
            self.stream.write("\n")
            self.stream.flush()


class Heartbeat:
    """Says what long work is doing, at most every ``interval_s`` (terminal or not)."""

    def __init__(
        self, label: str, stream: IO[str] | None = None, interval_s: float = LINE_INTERVAL_S
    ) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.interval_s = interval_s
        self._t0 = time.monotonic()
        self._last = self._t0

    def beat(self, what: str, force: bool = False) -> None:
        """Show ``what`` (with the time so far) if ``interval_s`` has passed, or ``force``."""
        now = time.monotonic()
        if force or now - self._last >= self.interval_s:
            self._last = now
            self.stream.write(f"{self.label}: {what} ({now - self._t0:.0f} s)\n")
            self.stream.flush()
