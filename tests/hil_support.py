"""Helpers for the driver and virtual-rig tests: a port backed by the firmware core, the rig as a
subprocess."""

from __future__ import annotations

import ctypes
import ctypes.util
import io
import json
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from hil.fwcore import FirmwareCore

REPO = Path(__file__).resolve().parent.parent

# Shared CI machines are noisy (this one: 2 vCPUs; the C timer floor itself, bench/timer_floor.c,
# stalls up to 70-85 ms under SCHED_FIFO on a busy day): end-to-end runs use a board watchdog and
# link timeout that ride over such gaps (0.5 s / 0.25 s, as tests/test_fail_closed.py) and do not
# stop on overruns; the tests that are about the timeouts set their own.
RELAXED = """\
[loop]
max_consecutive_overruns = 1000000
sched_fifo_priority = 5
[board]
watchdog_timeout_s = 0.5
link_timeout_s = 0.25
"""


def write_config(tmp_path: Path, text: str = RELAXED, name: str = "rig.toml") -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


class CorePort:
    """A pyserial-like port whose far end is a :class:`FirmwareCore`: deterministic, no threads, no
    pty.

    Every read that finds nothing buffered runs one board tick (encoders at ``counts``, |counts| <=
    2000) first, so board time advances one period per poll. ``inject`` queues raw bytes for the
    host (garbage, mutated frames).
    """

    def __init__(self, counts: tuple[int, int] = (0, 0)) -> None:
        self.core = FirmwareCore()
        self.counts = counts
        self.now_us = 1000
        self.core.tick(0, (0, 0))  # powered up at the encoder zero ...
        # ... then at the counts (within the default jump check)
        self.core.tick(self.now_us, counts)
        self.timeout: float | None = 0.0
        self.write_timeout = 0.05
        self._buf = bytearray()
        self._inject: list[bytes] = []
        self.written = bytearray()
        self.closed = False

    def fileno(self) -> int:
        raise io.UnsupportedOperation("no file descriptor")

    def reset_input_buffer(self) -> None:
        self._buf.clear()

    def inject(self, data: bytes) -> None:
        self._inject.append(data)

    def write(self, data: bytes) -> int:
        self.written += data
        self.core.rx_bytes(data)
        self._buf += self.core.tx()
        return len(data)

    def read(self, n: int) -> bytes:
        if not self._buf:
            self.now_us += 1000
            self.core.tick(self.now_us, self.counts)
            for chunk in self._inject:
                self._buf += chunk
            self._inject.clear()
            self._buf += self.core.tx()
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def close(self) -> None:
        self.closed = True


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the parent dies (no orphaned rigs after a crashed
    run)."""
    libc = ctypes.CDLL(ctypes.util.find_library("c") or None)
    libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG


class Rig:
    """``ecp-hil serve`` in a subprocess: the device path, the JSON events as they come, control
    commands."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "hil.cli", "serve", *args],
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=_die_with_parent,
        )
        assert self.proc.stdout is not None
        self.path = self.proc.stdout.readline().strip()
        if not self.path:
            raise RuntimeError(
                "ecp-hil serve printed no device path: "
                f"{self.proc.stderr.read() if self.proc.stderr else ''}"
            )
        self.events: list[dict[str, Any]] = []
        self._q: queue.Queue[dict[str, Any]] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            ev = json.loads(line)
            self.events.append(ev)
            self._q.put(ev)

    def wait_for(self, name: str, timeout: float = 10.0) -> dict[str, Any]:
        """The next event called ``name`` (events before it stay in :attr:`events`)."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                ev = self._q.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(
                    f"no {name!r} event within {timeout} s; events: {self.events}"
                ) from None
            if ev["event"] == name:
                return ev

    def named(self, name: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e["event"] == name]

    def send(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def stop(self) -> int:
        """SIGTERM, then the exit status (the final stats event is in :attr:`events`)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        time.sleep(0.05)
        return rc

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def ecp_rt(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    """``ecp-rt ARGS`` in a subprocess."""
    return subprocess.run(
        [sys.executable, "-m", "ecp_rt.cli.main", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
