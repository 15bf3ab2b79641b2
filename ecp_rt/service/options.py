"""What ``ecp-rt serve`` was asked to do, shared by its service process and its real-time
process, and the check of the experiments' log directory."""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ecp_rt.errors import LogError, UsageError

__all__ = ["DEFAULT_HOST", "ServiceOptions", "check_log_dir", "parse_listen"]

DEFAULT_HOST = "127.0.0.1"


@dataclass(frozen=True)
class ServiceOptions:
    """What ``ecp-rt serve`` was asked to do."""

    backend: str = "sim"
    config: str | None = None
    port: str | None = None
    log_dir: Path = field(default_factory=lambda: Path("runs"))
    telemetry_hz: float = 100.0  # samples per second to the live viewers (the log keeps all)
    realtime: bool = False  # real-time scheduling and memory locking in the real-time process
    # what the real-time process runs first (the CLI's log lines); picklable: it crosses spawn
    process_setup: Callable[[], None] | None = None


def check_log_dir(directory: Path) -> None:
    """Make the experiments' log directory if needed and check that a file can be made in it;
    :class:`LogError` naming the directory and the system's reason otherwise."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=directory, prefix=".ecp-rt-probe-"):
            pass
    except OSError as e:
        raise LogError(
            f"cannot write experiment logs in {directory}: {e.strerror or e} (--log-dir)"
        ) from None


def parse_listen(text: str, option: str = "--foxglove") -> tuple[str, int]:
    """``[HOST:]PORT`` of a listening option: ``8765`` is 127.0.0.1:8765; IPv6 as
    ``[::1]:8765``."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]") if sep else DEFAULT_HOST
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not (0 <= number <= 65535) or (sep and not host):
        raise UsageError(f"{option} takes [HOST:]PORT with PORT 0..65535, got {text!r}")
    return host, number
