"""Benchmark of the run log in a process of its own (RingLog + writer process) against the
in-process McapLogger (a writer thread sharing the loop's GIL).

    python bench/bench_ring.py [--seconds 15] [--runs 3] [--fifo] [--switch-us 100]

1. The loop side's cost of one ``log_sample`` [us], median of 20,000 back-to-back calls with the
   writer running: ``McapLogger.log_sample`` (a deque append; the packing happens later in the
   writer thread, in the same interpreter) against ``RingLog.log_sample`` (packs the record in place
   in the shared-memory ring).
2. The figure that matters: a 1 kHz loop thread that sleeps to absolute deadlines
   (``time.sleep`` to ``t0 + k * 1 ms``), works ``--compute-us`` of pure Python (holding the GIL,
   like the controller step), builds a fresh sample and logs it, for ``--seconds`` s: its wake-up
   lateness (``time.monotonic()`` after the wake-up against the deadline; that includes waiting
   for the GIL) p50/p99/max, and the ``log_sample`` call's own time p50/p99/max. With no log
   (the Python floor), McapLogger and RingLog + writer process, and the machine's floor
   (bench/timer_floor.c, a C thread on the same deadlines; absolute lateness) for context: all
   interleaved in each run, medians over ``--runs``.

The loop sleeps through bench/wake_stamp.c (built here with cc; ``time.sleep`` without a C
compiler), which stamps the moment the thread woke, in C, before Python takes the GIL back. Each
tick's lateness then splits into the kernel's share (the stamp minus the deadline) and the
interpreter's (Python's ``time.monotonic_ns()`` after the call minus the stamp: waiting for the
GIL that the writer thread holds, plus ctypes' own return of about a microsecond).

``--fifo``: SCHED_FIFO 49 for the loop thread (the writer thread or process keeps the normal
scheduler), as ``--realtime`` does. ``--switch-us``: the GIL switch interval the daemon sets
(loop.gil_switch_interval_us, 100 us by default; 0 leaves Python's 5 ms). Samples are
bench_logging's realistic 1 kHz run. No targets: the figures are printed for comparison.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_logging import realistic_run
from machine_floor import c_timer_floor

from ecp_rt.log.drain import LogWriterProcess
from ecp_rt.log.writer import McapLogger
from ecp_rt.runtime.rt import set_sched_fifo
from ecp_rt.runtime.sample import Sample

PERIOD_S = 1e-3
FIFO_PRIORITY = 49
KINDS = ("none", "thread", "process")
LABELS = {
    "none": "no log (Python floor)",
    "thread": "McapLogger (writer thread)",
    "process": "RingLog + writer process",
}


class NoLog:
    """No log at all: the loop's own floor."""

    def log_sample(self, sample: Sample) -> None:
        """Nothing."""


@contextmanager
def open_log(kind: str, path: Path, queue: int) -> Iterator[Any]:
    """The loop's log of ``kind`` (``none``; ``thread``: McapLogger; ``process``: RingLog + writer
    process), closed at the end."""
    if kind == "none":
        yield NoLog()
    elif kind == "thread":
        logger = McapLogger(path, queue_size=queue)
        try:
            yield logger
        finally:
            logger.close()
    else:
        writer = LogWriterProcess(path, queue_size=queue)
        try:
            yield writer.log
        finally:
            writer.close()


def call_cost_us(log: Any, samples: list[Sample], n: int = 20_000) -> float:
    """Median time of one ``log.log_sample`` call, back to back [us]."""
    costs = []
    clock = time.perf_counter_ns
    for i in range(n):
        s = samples[i % len(samples)]
        t0 = clock()
        log.log_sample(s)
        costs.append(clock() - t0)
    return statistics.median(costs) / 1e3


def percentiles(values: list[float]) -> dict[str, float]:
    """p50, p99 and max of ``values``."""
    v = sorted(values)
    return {"p50": v[len(v) // 2], "p99": v[int(len(v) * 0.99)], "max": v[-1]}


def fresh(s: Sample) -> Sample:
    """A copy of ``s`` made of new objects, as the loop builds each tick's sample from values it
    has just computed (in cache, unlike those of a sample made long before)."""
    z = 0.0
    return Sample(
        s.t_host_s + z, s.t_board_s + z, s.seq + 0, (s.counts[0] + 0, s.counts[1] + 0),
        (s.q_m[0] + z, s.q_m[1] + z), (s.r_m[0] + z, s.r_m[1] + z), tuple(v + z for v in s.xi),
        s.tau_d_n + z, s.u_n + z, s.tau_cmd_n + z, s.tau_n + z, s.lateness_us + z,
        s.compute_us + z, s.status + 0,
    )  # fmt: skip


def busy(us: float) -> None:
    """Pure-Python work for ``us`` microseconds (holds the GIL, as the controller step does)."""
    end = time.perf_counter() + us * 1e-6
    x = 0
    while time.perf_counter() < end:
        x += 1


def wake_stamp(tmp: Path) -> Callable[[int], int] | None:
    """bench/wake_stamp.c's ``sleep_until_stamp(deadline_ns) -> woke_ns`` through ctypes (the GIL
    released during the call), or None without a C compiler."""
    lib = tmp / "wake_stamp.so"
    if not lib.exists():
        src = Path(__file__).with_name("wake_stamp.c")
        cmd = ["cc", "-O2", "-std=c99", "-shared", "-fPIC", "-o", str(lib), str(src)]
        if subprocess.run(cmd, capture_output=True, check=False).returncode:
            return None
    fn = ctypes.CDLL(str(lib)).sleep_until_stamp
    fn.argtypes, fn.restype = [ctypes.c_int64], ctypes.c_int64
    return fn  # type: ignore[no-any-return]


def paced_loop(
    log: Any,
    samples: list[Sample],
    seconds: float,
    compute_us: float,
    fifo: bool,
    stamp: Callable[[int], int] | None = None,
) -> dict[str, Any]:
    """A 1 kHz loop thread logging one sample a tick: wake-up lateness and log_sample time
    [us]; with ``stamp`` (:func:`wake_stamp`) also the lateness's kernel and interpreter
    shares."""
    late: list[float] = []
    kernel: list[float] = []
    interpreter: list[float] = []
    call: list[float] = []
    result: dict[str, Any] = {}

    def run() -> None:
        if fifo:
            result["fifo"] = set_sched_fifo(FIFO_PRIORITY) or "SCHED_FIFO"
        now_ns, sleep, clock = time.monotonic_ns, time.sleep, time.perf_counter
        n = int(seconds / PERIOD_S)
        period_ns = round(PERIOD_S * 1e9)
        t0 = now_ns() + 10_000_000
        for k in range(n):
            due = t0 + k * period_ns
            if stamp is not None:
                woke = stamp(due)
                back = now_ns()
                kernel.append(max(0, woke - due) * 1e-3)
                interpreter.append((back - woke) * 1e-3)
            else:
                d = due - now_ns()
                if d > 0:
                    sleep(d * 1e-9)
                back = now_ns()
            late.append((back - due) * 1e-3)
            busy(compute_us)
            s = fresh(samples[k % len(samples)])
            c0 = clock()
            log.log_sample(s)
            call.append((clock() - c0) * 1e6)

    t = threading.Thread(target=run, name="paced-loop")
    t.start()
    t.join()
    result["lateness_us"] = percentiles(late)
    result["log_sample_us"] = percentiles(call)
    if stamp is not None:
        result["kernel_us"] = percentiles(kernel)
        result["interpreter_us"] = percentiles(interpreter)
    return result


def median_of(runs: list[dict[str, Any]], key: str) -> dict[str, float]:
    """Per percentile, the median over the runs."""
    return {p: statistics.median(r[key][p] for r in runs) for p in ("p50", "p99", "max")}


def fmt(d: dict[str, float]) -> str:
    """``p50 .. p99 .. max ..`` [us]."""
    return f"p50 {d['p50']:7.1f}  p99 {d['p99']:7.1f}  max {d['max']:8.1f} us"


def each_log(
    tmp: Path, queue: int, action: Callable[[Any], Any], kinds: tuple[str, ...] = KINDS
) -> dict[str, Any]:
    """``action(log)`` for each kind of log, on a fresh file."""
    out = {}
    for kind in kinds:
        with open_log(kind, tmp / f"{kind}-{time.monotonic_ns()}.mcap", queue) as log:
            out[kind] = action(log)
    return out


def main() -> None:
    """Run the benchmark and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="paced loop run length [s]")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--compute-us", type=float, default=100.0, help="Python work per tick [us]")
    ap.add_argument("--fifo", action="store_true", help="SCHED_FIFO 49 for the loop thread")
    ap.add_argument("--switch-us", type=float, default=100.0, help="GIL switch interval [us]")
    args = ap.parse_args()
    if args.switch_us > 0:
        sys.setswitchinterval(args.switch_us * 1e-6)
    samples = realistic_run(min(args.seconds, 60.0))
    queue = 100_000  # no drops in the back-to-back calls: both logs take every sample
    print(
        f"{os.cpu_count()} CPUs, Python {sys.version.split()[0]}, GIL switch interval "
        f"{sys.getswitchinterval() * 1e6:.0f} us, {args.runs} runs"
    )
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        logs = ("thread", "process")
        costs = [
            each_log(tmp, queue, lambda log: call_cost_us(log, samples), logs) for _ in range(3)
        ]
        print("log_sample, back to back (median of 20,000 calls, median of 3):")
        for kind in logs:
            print(f"  {LABELS[kind]:<27} {statistics.median(c[kind] for c in costs):6.2f} us")
        print(
            f"1 kHz loop thread, {args.seconds:g} s, {args.compute_us:g} us of work a tick"
            f"{', SCHED_FIFO ' + str(FIFO_PRIORITY) if args.fifo else ''}:"
        )
        stamp = wake_stamp(tmp)
        if stamp is None:
            print("  (no C compiler: no wake-up stamp, the lateness is not split)")
        runs, floors = [], []
        for _ in range(args.runs):
            floor = c_timer_floor(args.seconds, args.fifo, tmp)
            floors += [floor["absolute"]] if floor is not None else []
            runs.append(
                each_log(
                    tmp,
                    queue,
                    lambda log: paced_loop(
                        log, samples, args.seconds, args.compute_us, args.fifo, stamp
                    ),
                )
            )
        if floors:
            floor = {p: statistics.median(f[p] for f in floors) for p in ("p50", "p99", "max")}
            print(f"  {'C timer floor':<27} lateness    {fmt(floor)}")
        for kind in KINDS:
            mine = [r[kind] for r in runs]
            print(f"  {LABELS[kind]:<27} lateness    {fmt(median_of(mine, 'lateness_us'))}")
            print(f"  {'':<27} log_sample  {fmt(median_of(mine, 'log_sample_us'))}")
            if stamp is not None:
                print(f"  {'':<27} kernel      {fmt(median_of(mine, 'kernel_us'))}")
                print(f"  {'':<27} interpreter {fmt(median_of(mine, 'interpreter_us'))}")
            for r in mine:
                print(f"  {'':<29}run: lateness {fmt(r['lateness_us'])}")
            for note in {r.get("fifo") for r in mine} - {None, "SCHED_FIFO"}:
                print(f"  {'':<29}{note}")


if __name__ == "__main__":
    main()
