"""Throughput of ``slmpcgen sweep`` against serial runs, side by side in one process.

    python benchmarks/sweep_throughput.py [--runs 200] [--serial 100] [--duration S]

Runs ``--serial`` VSA closed loops (generated C, ``m_l`` drawn in +-10 %) one after the other in
this process, then ``--runs`` of them on a Dask LocalCluster (one worker process per core),
and prints the wall times, their ratio (the issue's target: 200 runs of 16 s in at most 4x the
time of 100 serial runs on 2 cores) and where a run's time goes. Every other work on the machine
slows both sides: run it alone.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: small matrices, one thread

from slmpcgen.tools.sweep import SweepResult, SweepSettings, run_sweep

ROOT = Path(__file__).resolve().parent.parent
MODEL = ROOT / "examples" / "vsa_reaction_wheel.yaml"
REFERENCE = ROOT / "examples" / "vsa_reference_16s.csv"


def settings(runs: int, workers: int, duration: float | None) -> SweepSettings:
    return SweepSettings(model=str(MODEL), reference=str(REFERENCE), runs=runs,
                         duration=duration, vary=("m_l=-10%:+10%",), workers=workers)


def row(label: str, result: SweepResult, total: float) -> str:
    runs = len(result.rows)
    work = [sum(r.seconds[i] for r in result.rows) / runs for i in range(3)]
    rest = work[0] - work[1] - work[2]
    return (f"| {label} | {runs} | {result.seconds:.1f} | {total:.1f} | "
            f"{result.seconds / runs:.2f} | {work[0]:.2f} | {work[1]:.2f} | {work[2]:.2f} | "
            f"{rest:.2f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--serial", type=int, default=None, help="default: runs / 2")
    parser.add_argument("--duration", type=float, default=None, help="default: the 16 s")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args()
    serial_runs = args.serial if args.serial is not None else max(1, args.runs // 2)

    start = time.perf_counter()
    serial = run_sweep(settings(serial_runs, 0, args.duration))
    serial_total = time.perf_counter() - start
    start = time.perf_counter()
    swept = run_sweep(settings(args.runs, args.workers, args.duration))
    swept_total = time.perf_counter() - start
    assert swept.rows[:serial_runs] == serial.rows, "the sweep's rows differ from serial runs"

    print(f"VSA closed loops of {serial.duration:g} s ({serial.steps} steps), generated C, "
          f"m_l drawn in +-10 %; {os.cpu_count()} cores")
    print()
    print("| | runs | wall of the runs [s] | with the build [s] | wall per run [s] | "
          "work per run [s] | controller steps | plant model | plant integration and loop |")
    print("|---|---|---|---|---|---|---|---|---|")
    print(row("serial, in this process", serial, serial_total))
    print(row(f"sweep, LocalCluster of {args.workers}", swept, swept_total))
    ratio = swept.seconds / serial.seconds
    print()
    print(f"ratio: {args.runs} swept runs took {ratio:.2f}x the wall time of {serial_runs} "
          f"serial runs (target <= 4x); per run {serial.seconds / serial_runs:.2f} s serial, "
          f"{swept.seconds / args.runs:.2f} s swept (speed-up "
          f"{serial.seconds / serial_runs / (swept.seconds / args.runs):.2f} on "
          f"{args.workers} workers); the first {serial_runs} rows are identical")


if __name__ == "__main__":
    main()
