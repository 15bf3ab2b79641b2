"""Checks around every test: it leaves no thread or child process running behind it, and the test
run writes nothing into the repository's runs/ (tests pass --log or --no-log)."""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parent.parent
_GRACE_S = 2.0  # a thread or process told to stop in teardown may take this long to go
# Process-wide helpers that libraries start once and keep for the life of the interpreter, by
# design (they end with it): Python's and loky's resource trackers (one each, shared by every pool)
# and distributed's offload thread pool. Nothing a test or ecp-rt starts may match these.
_LIBRARY_SINGLETON_PROCESSES = ("resource_tracker import main",)
_LIBRARY_SINGLETON_THREADS = ("Dask-Offload",)


def _is_library_singleton(pid: int) -> bool:
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return False
    return any(marker in cmdline for marker in _LIBRARY_SINGLETON_PROCESSES)


def _children() -> set[int]:
    """PIDs of this process's live (not zombie) children, from /proc."""
    me, found = os.getpid(), set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (comm) "
        if int(fields[1]) == me and fields[0] != "Z" and not _is_library_singleton(int(entry.name)):
            found.add(int(entry.name))
    return found


def _threads() -> set[threading.Thread]:
    """Live threads, without the libraries' process-wide pools."""
    return {t for t in threading.enumerate() if not t.name.startswith(_LIBRARY_SINGLETON_THREADS)}


def _settle(alive: Callable[[], set[Any]], grace_s: float) -> set[Any]:
    """What ``alive()`` still returns after up to ``grace_s``."""
    t_end = time.monotonic() + grace_s
    left = alive()
    while left and time.monotonic() < t_end:
        time.sleep(0.02)
        left = alive()
    return left


@pytest.fixture(autouse=True)
def _no_leftover_threads_or_processes() -> Iterator[None]:
    threads = _threads()
    children = _children()
    yield
    new_threads = _settle(lambda: _threads() - threads, _GRACE_S)
    new_children = _settle(lambda: _children() - children, _GRACE_S)
    for pid in new_children:  # do not let one leak spill into the next test
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    problems = [f"thread {t.name!r} still running" for t in new_threads]
    problems += [f"child process {pid} still running (killed now)" for pid in new_children]
    assert not problems, "the test left behind: " + "; ".join(problems)


@pytest.fixture(autouse=True, scope="session")
def _nothing_written_to_the_repository_runs_dir() -> Iterator[None]:
    runs = REPO / "runs"
    before = set(runs.iterdir()) if runs.is_dir() else set()
    yield
    after = set(runs.iterdir()) if runs.is_dir() else set()
    assert after <= before, f"tests wrote default logs into {runs}: {sorted(after - before)}"
