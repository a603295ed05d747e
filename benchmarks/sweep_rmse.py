"""The VSA psi RMSE over perturbed plants: the README's table.

    python benchmarks/sweep_rmse.py [--runs 100] [--seed 0] [--duration S]

For each mode (slmpc, ltv), generated C on the 16 s reference: the ideal plant (one run: it is
deterministic), an input delay of one sample (one run), m_l drawn uniformly in +-10 % (``--runs``
runs), and both together (``--runs`` runs), each sweep on a Dask LocalCluster. The same seed
gives every mode the same draws. Prints a Markdown table of the psi RMSE in degrees.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: small matrices, one thread

import numpy as np

from slmpcgen.tools.sweep import SweepResult, SweepSettings, run_sweep

ROOT = Path(__file__).resolve().parent.parent
MODEL = ROOT / "examples" / "vsa_reaction_wheel.yaml"
REFERENCE = ROOT / "examples" / "vsa_reference_16s.csv"
PLANTS = (("ideal plant", False, False), ("delay 1", True, False),
          ("m_l +-10 %", False, True), ("delay 1 + m_l +-10 %", True, True))


def line(mode: str, plant: str, result: SweepResult) -> str:
    done = [r for r in result.rows if r.status != "error"]
    psi = np.degrees([r.rmse[0] for r in done])
    failed = sum(1 for r in result.rows if r.status == "failed")
    stopped = len(result.rows) - len(done)
    if len(psi) == 1:
        cells = f"{psi[0]:.3f} | | | | |"
    else:
        q = np.quantile(psi, (0.0, 0.05, 0.5, 0.95, 1.0))
        cells = " | ".join(f"{v:.3f}" for v in q) + " |"
    return (f"| {mode} | {plant} | {len(result.rows)} | {cells} {failed} | {stopped} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=None, help="default: the 16 s")
    args = parser.parse_args()
    start = time.perf_counter()
    lines = []
    for mode in ("slmpc", "ltv"):
        for label, delayed, varied in PLANTS:
            settings = SweepSettings(
                model=str(MODEL), reference=str(REFERENCE), duration=args.duration,
                runs=args.runs if varied else 1, seed=args.seed, mode=mode,  # type: ignore[arg-type]
                vary=("m_l=-10%:+10%",) if varied else (), delay=1 if delayed else None,
                workers=0 if not varied else None)
            lines.append(line(mode, label, run_sweep(settings)))
            print(lines[-1], flush=True)
    print()
    print(f"psi RMSE [deg], VSA 16 s, generated C; seed {args.seed} "
          f"({time.perf_counter() - start:.0f} s)")
    print()
    print("| mode | plant | runs | min (or the run) | p5 | median | p95 | max | runs with "
          "steps not solved | runs stopped |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for text in lines:
        print(text)


if __name__ == "__main__":
    main()
