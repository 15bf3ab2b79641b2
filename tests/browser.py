"""Debian's chromium for the dashboard's browser tests and benchmark, driven by Playwright.

Playwright's own browser download cannot work on these machines; the system package can
(`.ci/run` installs it). The flags keep Chromium off this machine's closed network (no background
connections, no QUIC), which otherwise refuses its many connection attempts.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def have_chromium() -> bool:
    """True if the system's chromium is installed."""
    return Path(CHROMIUM).exists()


def launch(playwright: Any) -> Any:
    """A headless Chromium browser of ``playwright`` (``sync_playwright()``'s)."""
    return playwright.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
