"""Benchmark of the control loop on the sim backend, as the daemon runs it (`ecp-rt run`
subprocesses).

    python bench/bench_loop.py [--duration 60] [--runs 3] [--fast-duration 10] [--json]

Each run is a fresh `ecp-rt run --backend sim --log ... --json` process (H-infinity controller,
perturbed scenario, logging on), so the figures include the log writer thread and the GIL. The
overrun policy is relaxed for the benchmark (loop.max_consecutive_overruns = 10^6) so that a run
lasts its duration and every overrun is counted instead of ending it.

Figures (medians over the runs):

1. 1 kHz for ``--duration`` s, logging on: lateness p50/p99/max, overruns, log drops, compute;
   default mode and ``--realtime`` (SCHED_FIFO 49, mlockall, 1 ns timer slack where permitted).
2. The same at 5 kHz (``--rates`` picks the rates).
3. ``--fast``: a ``--fast-duration`` s experiment at 1 kHz, how many times faster than real time
   (loop only, and the whole command including start-up and the design), perturbed (the plant's
   slow path: a disturbance at every sub-step) and unperturbed.
4. The machine's floor, measured in the same run and interleaved with the daemon's: before each
   real-time run, bench/timer_floor.c (a C thread that only sleeps to absolute deadlines,
   clock_nanosleep) for as long at the same rate, with SCHED_FIFO when the run is ``--realtime``.
   For context also a bare Python ``time.sleep`` loop to 1 ms deadlines.
5. With ``--gil-compare``: 1 kHz ``--realtime`` with the configured GIL switch interval and with
   Python's own 5 ms (``loop.gil_switch_interval_us = 0``), runs interleaved, to show what it buys.

Targets, judged against the machine (a "judged" line per figure, from the medians): at 1 kHz with
logging, lateness p99 <= the floor's p99 + 100 us and overruns <= 2x the floor's over the same
time (the same rule is printed for the other rates); 0 log drops; fast mode >= 10x real time for
a 10 s run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine_floor import c_timer_floor, judge, median_floor

# counts every overrun instead of stopping
RELAXED = Path(__file__).with_name("relaxed.toml").read_text()
REALTIME = RELAXED  # --realtime with the configured defaults (SCHED_FIFO 49, mlockall)
LOOP_MARGIN_US = 100.0  # the daemon's lateness p99 may exceed the floor's by this much


def ecp_rt_run(args: list[str], cfg_text: str, tmp: Path, scenario: str = "perturbed") -> dict:
    """One `ecp-rt run ... --json` subprocess; its JSON summary plus the command's wall time."""
    cfg = tmp / "bench.toml"
    cfg.write_text(cfg_text)
    log = tmp / "bench.mcap"
    cmd = [
        sys.executable,
        "-m",
        "ecp_rt.cli.main",
        "run",
        "--backend",
        "sim",
        "--scenario",
        scenario,
        "--config",
        str(cfg),
        "--log",
        str(log),
        "--overwrite",  # one scratch log, replaced by each run
        "--json",
        *args,
    ]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    try:
        d = json.loads(proc.stdout)  # also after a safety stop (exit 6): the summary says why
    except json.JSONDecodeError:
        raise SystemExit(f"run failed ({proc.returncode}): {proc.stderr.strip()}") from None
    d["command_wall_s"] = wall
    d["warnings"] = [line for line in proc.stderr.splitlines() if "warning" in line]
    return d


def sleep_floor(seconds: float, period: float = 1e-3) -> dict:
    """Lateness of a bare sleep loop to absolute deadlines (us): what the host gives any process."""
    n = int(seconds / period)
    now, sleep = time.monotonic, time.sleep
    t0 = now()
    lat = []
    for k in range(1, n + 1):
        due = t0 + k * period
        d = due - now()
        if d > 0:
            sleep(d)
        lat.append((now() - due) * 1e6)
    lat.sort()
    return {"p50": lat[n // 2], "p99": lat[int(n * 0.99)], "max": lat[-1]}


def median(runs: list[dict], *path: str) -> float:
    vals = []
    for r in runs:
        v = r
        for p in path:
            v = v[p]
        vals.append(float(v) if v is not None else float("nan"))
    return statistics.median(vals)


def summarize(label: str, runs: list[dict]) -> dict:
    s = {
        "label": label,
        "runs": len(runs),
        "lateness_us": {k: median(runs, "lateness_us", k) for k in ("p50", "p99", "max")},
        "compute_us": {k: median(runs, "compute_us", k) for k in ("p50", "p99", "max")},
        "overruns": median(runs, "overruns"),
        "log_dropped": median(runs, "log_dropped"),
        "samples": median(runs, "samples"),
        "stops": [r["stop_reason"] for r in runs if r["stop_kind"] != "duration"],
        "per_run": [
            {
                "lateness_us": r["lateness_us"],
                "overruns": r["overruns"],
                "log_dropped": r["log_dropped"],
                "compute_us": r["compute_us"],
            }
            for r in runs
        ],
        "warnings": sorted({w for r in runs for w in r["warnings"]}),
    }
    return s


def print_rt(s: dict) -> None:
    la, co = s["lateness_us"], s["compute_us"]
    print(
        f"  {s['label']:<32} lateness p50 {la['p50']:7.0f}  p99 {la['p99']:7.0f}  max "
        f"{la['max']:8.0f} us | "
        f"compute p50 {co['p50']:4.0f}  p99 {co['p99']:5.0f} us | overruns {s['overruns']:6.0f} | "
        f"log drops {s['log_dropped']:.0f}"
    )
    for r in s["per_run"]:
        la = r["lateness_us"]
        print(
            f"  {'':<34}run: p50 {la['p50']:5.0f}  p99 {la['p99']:7.0f}  max {la['max']:8.0f} us, "
            f"overruns {r['overruns']}, drops {r['log_dropped']}"
        )
    for w in s["warnings"]:
        print(f"  {'':<34}{w}")
    for stop in s["stops"]:
        print(f"  {'':<34}a run ended early: {stop}")
    sys.stdout.flush()


def print_floor(floor: dict | None, fifo: bool) -> None:
    if floor is None:
        print("  C timer floor: not measured (no C compiler)")
        return
    a = floor["absolute"]
    print(
        f"  {'C timer floor' + (', SCHED_FIFO' if fifo else ''):<32} lateness p50 "
        f"{floor['p50']:7.0f}  p99 {floor['p99']:7.0f}  max {floor['max']:8.0f} us | "
        f"overruns {floor['overruns']:6.0f}  (median of {floor['runs']}, interleaved; on its "
        f"earliest wake-up's grid; absolute p50 {a['p50']:.0f}, p99 {a['p99']:.0f} us)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--duration", type=float, default=60.0, help="seconds per real-time run (default 60)"
    )
    ap.add_argument(
        "--runs", type=int, default=3, help="runs per figure; medians are quoted (default 3)"
    )
    ap.add_argument(
        "--fast-duration",
        type=float,
        default=10.0,
        help="simulated seconds of the fast run (default 10)",
    )
    ap.add_argument(
        "--rates",
        default="1000,5000",
        help="real-time rates in Hz, comma-separated (default 1000,5000)",
    )
    ap.add_argument(
        "--only",
        choices=("realtime", "fast"),
        help="run only the real-time or only the fast-mode figures",
    )
    ap.add_argument(
        "--gil-compare",
        action="store_true",
        help="also run 1 kHz --realtime with Python's 5 ms GIL switch interval",
    )
    ap.add_argument("--json", action="store_true", help="print all figures as JSON")
    args = ap.parse_args()

    text = not args.json
    out: dict = {"cpus": os.cpu_count(), "load_before": os.getloadavg()}
    if text:
        print(
            f"ecp-rt loop benchmark: sim backend, hinf controller, logging on; {args.runs} runs "
            "each, medians; "
            f"{out['cpus']} CPUs; load {out['load_before'][0]:.2f}",
            flush=True,
        )
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        realtime, fast_mode = args.only != "fast", args.only != "realtime"
        floor = (
            []
            if not realtime
            else [sleep_floor(min(args.duration, 10.0)) for _ in range(args.runs)]
        )
        f = out["sleep_floor_us"] = (
            {k: statistics.median(x[k] for x in floor) for k in ("p50", "p99", "max")}
            if floor
            else {}
        )
        if text and realtime:
            print(
                f"host floor (bare sleep loop, 1 ms deadlines): lateness p50 {f['p50']:.0f}  p99 "
                f"{f['p99']:.0f}  "
                f"max {f['max']:.0f} us",
                flush=True,
            )
            print(f"real time, perturbed scenario, {args.duration:g} s per run:", flush=True)
        dur = ["--duration", str(args.duration)]
        figures = []
        for rate in (float(r) for r in args.rates.split(",")) if realtime else ():
            name = f"{rate / 1000:g}khz"
            figures += [
                (name, f"{rate / 1000:g} kHz", ["--rate", repr(rate)], RELAXED),
                (
                    f"{name}_realtime",
                    f"{rate / 1000:g} kHz --realtime",
                    ["--rate", repr(rate), "--realtime"],
                    REALTIME,
                ),
            ]
        for key, label, extra, cfg_text in figures:
            rate = float(extra[1])
            fifo = "--realtime" in extra
            floors, runs = [], []
            for _ in range(args.runs):  # interleaved: floor, daemon, floor, daemon, ...
                floors.append(c_timer_floor(args.duration, fifo, tmp, rate))
                runs.append(ecp_rt_run([*dur, *extra], cfg_text, tmp))
            out[key] = summarize(label, runs)
            floor = out[key]["c_timer_floor_us"] = median_floor(floors)
            verdict = out[key]["judged"] = judge(
                label,
                out[key]["lateness_us"]["p99"],
                out[key]["overruns"],
                floor,
                LOOP_MARGIN_US,
            )
            if text:
                print_floor(floor, fifo)
                print_rt(out[key])
                print(f"  {verdict['line']}", flush=True)
        if realtime and args.gil_compare:
            # interleaved, so that the machine's changing load hits both settings alike
            gil_runs: dict[str, list[dict]] = {"configured": [], "5 ms": []}
            for _ in range(args.runs):
                gil_runs["configured"].append(ecp_rt_run([*dur, "--realtime"], REALTIME, tmp))
                gil_runs["5 ms"].append(
                    ecp_rt_run([*dur, "--realtime"], REALTIME + "gil_switch_interval_us = 0\n", tmp)
                )
            for name, runs in gil_runs.items():
                key = "gil_compare_" + name.replace(" ", "")
                out[key] = summarize(f"1 kHz --realtime, GIL {name}", runs)
                if text:
                    print_rt(out[key])
        for scenario in ("perturbed", "unperturbed") if fast_mode else ():
            fast = [
                ecp_rt_run(
                    ["--fast", "--duration", str(args.fast_duration)], RELAXED, tmp, scenario
                )
                for _ in range(args.runs)
            ]
            fa = out[f"fast_{scenario}"] = {
                "scenario": scenario,
                "simulated_s": args.fast_duration,
                "speed_loop_x": median(fast, "speed_vs_real_time"),
                "speed_command_x": statistics.median(
                    args.fast_duration / r["command_wall_s"] for r in fast
                ),
                "loop_wall_s": median(fast, "loop_wall_s"),
                "command_wall_s": statistics.median(r["command_wall_s"] for r in fast),
                "log_dropped": median(fast, "log_dropped"),
                "per_run_speed_loop_x": [r["speed_vs_real_time"] for r in fast],
            }
            if text:
                print(
                    f"fast mode, {fa['simulated_s']:g} s at 1 kHz, {scenario}: "
                    f"{fa['speed_loop_x']:.1f}x real time (loop, "
                    f"{fa['loop_wall_s']:.2f} s), {fa['speed_command_x']:.1f}x for the whole "
                    f"command ({fa['command_wall_s']:.2f} s "
                    f"incl. start-up and design); log drops {fa['log_dropped']:.0f}; runs "
                    f"{', '.join(f'{x:.1f}x' for x in fa['per_run_speed_loop_x'])}",
                    flush=True,
                )
    out["load_after"] = os.getloadavg()
    if text:
        print(f"load after: {out['load_after'][0]:.2f}")
    else:
        json.dump(out, sys.stdout, indent=2)
        print()


if __name__ == "__main__":
    main()
