"""Benchmark of the MCAP run log: writer-thread throughput, loop-side cost, bytes per sample.

    python bench/bench_logging.py [--runs 5] [--seconds 60] [--json]

The process is pinned to one core. Signals are a realistic 60 s run at 1 kHz: a simulated
two-cart plant with backlash, Coulomb + viscous friction and a 0.2 sin(10 t) N disturbance under a
saturated PD law, set-point steps every 10 s, encoders quantized at 2266 counts/cm with noise,
an alpha-beta filter for the state, jittered host time and lateness/compute times.

Throughput: the samples are queued while the writer thread sleeps, then ``close()`` is timed:
it drains the queue, packs, chunks, compresses and writes the summary, on one core. Wall-clock
rate and rate per CPU-second (the latter is not affected by other load on the core).
Targets: >= 20,000 samples/s and <= 150 bytes/sample (zstd).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ecp_rt.log.writer import McapLogger
from ecp_rt.runtime.sample import Sample

COUNTS_PER_M = 226_600.0  # 2266 counts/cm
DT = 1e-3


def realistic_run(seconds: float = 60.0, seed: int = 1) -> list[Sample]:
    """Samples of a simulated closed-loop run at 1 kHz (see the module docstring)."""
    rng = random.Random(seed)
    m1, m2, s1, s2, fc1, fc2, k, c = 1.3, 1.0, 2.0, 1.5, 0.30, 0.20, 400.0, 0.010
    qi, vi, qo, vo = -0.03, 0.0, -0.02, 0.0  # x(0) of the paper, set points at 0 first
    xi = [0.0] * 5
    x3 = 0.0
    t_host = 1234.567
    out: list[Sample] = []
    for n in range(int(seconds / DT)):
        t = n * DT
        qdo = 0.02 * ((n // 10_000) % 3 - 1)  # set-point steps every 10 s: 0, +2 cm, -2 cm
        qdi = qdo
        # encoders: quantized, with a little noise
        c1 = round(qi * COUNTS_PER_M + rng.gauss(0, 0.3))
        c2 = round(qo * COUNTS_PER_M + rng.gauss(0, 0.3))
        qm = (c1 / COUNTS_PER_M, c2 / COUNTS_PER_M)
        # alpha-beta filter of both carts, integral of the cart-2 error
        for pos_i, vel_i, meas, ref in ((0, 1, qm[0], qdi), (3, 4, qm[1], qdo)):
            pred = xi[pos_i] + DT * xi[vel_i]
            r = (meas - ref) - pred
            xi[pos_i] = pred + 0.2 * r
            xi[vel_i] += 20.0 * r
        x3 += DT * xi[3]
        xi[2] = x3
        tau_d = -0.01 * x3 - 0.1 * xi[3] - 0.01 * xi[4]
        u = -(300.0 * xi[3] + 80.0 * xi[0] + 25.0 * xi[1] + 10.0 * xi[4])
        tau_cmd = tau_d + u
        tau = max(-10.0, min(10.0, tau_cmd))
        lateness = abs(rng.gauss(25.0, 12.0))
        compute = 140.0 + abs(rng.gauss(0, 25.0))
        t_host += DT + rng.gauss(0, 8e-6)
        out.append(
            Sample(
                t_host,
                t,
                n,
                (c1, c2),
                qm,
                (qdi, qdo),
                tuple(xi),
                tau_d,
                u,
                tau_cmd,
                tau,
                lateness,
                compute,
                0x1 | (0x4 if tau != tau_cmd else 0),
            )
        )
        # plant: backlash dead zone, viscous + Coulomb friction (stiction), semi-implicit Euler
        d = qi - qo
        tb = k * (d - c / 2) if d >= c / 2 else k * (d + c / 2) if d <= -c / 2 else 0.0
        w = 0.2 * math.sin(10 * t)
        for q_v, m, sg, fc, f in ((0, m1, s1, fc1, tau + w - tb), (1, m2, s2, fc2, tb)):
            v = vi if q_v == 0 else vo
            if v == 0.0 and abs(f) <= fc:
                a = 0.0
            else:
                a = (f - sg * v - fc * math.copysign(1.0, v if v != 0.0 else f)) / m
            nv = v + DT * a
            if v != 0.0 and nv * v < 0:  # crossing zero: friction stops the cart
                nv = 0.0
            if q_v == 0:
                vi = nv
            else:
                vo = nv
        qi += DT * vi
        qo += DT * vo
    return out


def write_log(
    path: Path, samples: list[Sample], compression: str = "zstd"
) -> tuple[float, float, int]:
    """Queue all samples with the writer asleep, then time ``close()``.

    Returns (wall-clock s, CPU s of the process: the writer thread, the main thread only waits,
    bytes).
    """
    log = McapLogger(path, queue_size=len(samples) + 100, poll_s=3600.0, compression=compression)
    log.write_metadata("config", {"toml": "# bench\n"})
    log.log_event("enable", {})
    for s in samples:
        log.log_sample(s)
    log.log_event("shutdown", {"reason": "end of bench"})
    t0, c0 = time.perf_counter(), time.process_time()
    stats = log.close()
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    assert stats.samples_written == len(samples) and stats.samples_dropped == 0, stats
    return dt, cpu, stats.bytes


def loop_side_cost_ns(samples: list[Sample], n: int = 20_000) -> float:
    """Median cost of one ``log_sample`` call on the loop thread [ns] (writer running)."""
    with tempfile.TemporaryDirectory() as d:
        log = McapLogger(Path(d) / "loop.mcap")
        costs = []
        for i in range(n):
            s = samples[i % len(samples)]
            t0 = time.perf_counter_ns()
            log.log_sample(s)
            costs.append(time.perf_counter_ns() - t0)
        log.close()
    return statistics.median(costs)


def json_encoding(samples: list[Sample]) -> tuple[float, float]:
    """For comparison: bytes per sample and samples/s of the same data as JSON messages
    (zstd chunks holding the same 0.25 s of samples)."""
    from mcap.writer import Writer

    def text(s: Sample) -> bytes:
        d = s._asdict()
        d["counts"], d["q_m"], d["xi"] = list(s.counts), list(s.q_m), list(s.xi)
        return json.dumps(d, separators=(",", ":")).encode()

    buf = io.BytesIO()
    w = Writer(buf, chunk_size=250 * len(text(samples[0])))
    w.start()
    ch = w.register_channel("/sample", "json", w.register_schema("S", "jsonschema", b"{}"))
    t0 = time.perf_counter()
    for s in samples:
        t = int(s.t_host_s * 1e9)
        w.add_message(ch, t, text(s), t)
    w.finish()
    return len(buf.getvalue()) / len(samples), len(samples) / (time.perf_counter() - t0)


def main() -> None:
    """Run the benchmark and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument(
        "--json", action="store_true", help="also measure a JSON encoding for comparison"
    )
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    samples = realistic_run(args.seconds)
    n = len(samples)
    print(f"{n} samples ({args.seconds:g} s at 1 kHz), one core, {args.runs} runs")
    with tempfile.TemporaryDirectory() as d:
        for comp in ("zstd", "lz4"):
            rates: list[float] = []
            cpu_rates: list[float] = []
            size = 0
            for r in range(args.runs):
                dt, cpu, size = write_log(Path(d) / f"run{r}.mcap", samples, comp)
                rates.append(n / dt)
                cpu_rates.append(n / cpu)
            print(
                f"  {comp:4s}: writer throughput {statistics.median(rates):9,.0f} samples/s "
                "wall-clock "
                f"(median; min {min(rates):,.0f}), {statistics.median(cpu_rates):9,.0f} samples "
                "per CPU-second; "
                f"{size / n:6.1f} bytes/sample, {size / 1e6:.2f} MB for the run"
            )
    print(f"  loop side: log_sample {loop_side_cost_ns(samples):.0f} ns (median)")
    if args.json:
        json_size, json_rate = json_encoding(samples)
        print(
            f"  JSON encoding, for comparison: {json_size:.1f} bytes/sample, {json_rate:,.0f} "
            "samples/s"
        )


if __name__ == "__main__":
    main()
