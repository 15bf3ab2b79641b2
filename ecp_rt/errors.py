"""Errors a user can cause, each carrying the exit code the CLI returns for it."""

from __future__ import annotations


class EcpRtError(Exception):
    """Base of user-facing errors: the CLI prints the message (no traceback) and exits with
    `exit_code`."""

    exit_code = 1


class ConfigError(EcpRtError):
    """A configuration file or value is missing, malformed or out of range."""

    exit_code = 2

    def __init__(self, message: str, *, key: str | None = None, source: str | None = None) -> None:
        self.key = key
        self.source = source
        where = " ".join(part for part in (source and f"{source}:", key) if part)
        super().__init__(f"config error: {where} {message}".replace("  ", " ").strip())


class DesignError(EcpRtError):
    """The H-infinity design cannot be computed as requested (infeasible gamma, failed assumption,
    ...)."""

    exit_code = 3


class LogError(EcpRtError):
    """An MCAP run log cannot be written or read (unwritable path, not MCAP, empty, damaged)."""

    exit_code = 4


class OutputError(EcpRtError):
    """An output file or directory (figures, a report, a CSV export) cannot be written."""

    exit_code = 4


class UsageError(EcpRtError):
    """Options that do not go together (e.g. ``--fast`` with a real board), or an unknown name."""

    exit_code = 2
