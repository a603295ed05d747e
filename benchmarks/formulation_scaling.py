"""Step time of the condensed and the sparse formulation for growing horizons: the growth law.

For the VSA example and the 21-state three-joint chain, horizons 10, 20, 40, 80 and 160, each
formulation (condensed: the ``active_set`` backend; sparse: ``ipm``) is generated, compiled
(the loader's flags, -O2) and run in a closed loop on the first ``--steps`` steps of the
model's reference (default: the whole reference) with the generated C as the controller; the
step times are measured around ``<name>_step`` through cffi (a few microseconds of call overhead
included, the same on both sides), both formulations in the same run. Prints a Markdown table,
the growth exponent of the median step time in N (least-squares slope of log time on log N),
each formulation's median at 4N against its median at N (4x is linear growth), and the ratio of
the two formulations at each N (median, p99 and max).

The window matters: a longer horizon sees the reference's steps earlier, so the first 100 steps
of the VSA's reference hold more of the N = 80 controller's hard steps than of the N = 20 one's
(measured 2026-12-18: sparse 5.5x faster than condensed at N = 80 in the first 100 steps,
1.8-2.0x over the whole reference in two runs). Compare horizons on the whole reference.

    python benchmarks/formulation_scaling.py [--steps K] [--horizons 10,20,40,80,160]

A condensed case whose dense QP would exceed ``--max-condensed`` variables is skipped (its
Cholesky alone is (N nu)^3 / 3 flops per step: 1e8 at N nu = 960).
"""

from __future__ import annotations

import argparse
import os
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Literal

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: small matrices, one thread

import numpy as np

from slmpcgen.codegen.emit import generate
from slmpcgen.model.numeric import NumericModel, initial_conditions
from slmpcgen.model.spec import ModelSpec, load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import load_reference, simulate

ROOT = Path(__file__).resolve().parent.parent
CASES = (("vsa_reaction_wheel", "vsa_reference_16s.csv"),
         ("vsa_chain3", "vsa_chain3_reference.csv"))
Formulation = Literal["condensed", "sparse"]
FORMULATIONS: tuple[tuple[Formulation, str], ...] = (("condensed", "active_set"),
                                                    ("sparse", "ipm"))


def with_horizon(spec: ModelSpec, horizon: int, kind: Formulation, backend: str) -> ModelSpec:
    mpc = replace(spec.mpc, horizon=horizon, formulation=kind, auto_formulation=False)
    return replace(spec, mpc=mpc, solver=replace(spec.solver, backend=backend))


def run(spec: ModelSpec, model: NumericModel, reference_csv: Path, steps: int | None
        ) -> tuple[np.ndarray, int, int]:
    """Step times [s] of the C closed loop (the first ``steps`` steps, ``None``: the whole
    reference), the failed steps and the workspace bytes."""
    duration = None if steps is None else (steps - 1) * spec.mpc.sample_time
    reference = load_reference(reference_csv, spec, duration)
    x0, u0 = initial_conditions(spec)
    with tempfile.TemporaryDirectory() as tmp:
        made = generate(spec, Path(tmp) / spec.name)
        controller = GeneratedController(made.folder, Path(tmp) / "build")
        result = simulate(spec, model, controller, reference, x0, u0)
    return np.asarray(result.step_seconds), result.metrics.failures, made.workspace_bytes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=None,
                        help="first steps of each reference (default: the whole reference)")
    parser.add_argument("--horizons", default="10,20,40,80,160")
    parser.add_argument("--max-condensed", type=int, default=500,
                        help="largest N * nu of a condensed case (default 500)")
    args = parser.parse_args()
    horizons = [int(h) for h in args.horizons.split(",")]
    rows = ["| model | N | formulation | step median [us] | p99 [us] | max [us] | failed | "
            "workspace [KiB] |", "|---|---|---|---|---|---|---|---|"]
    stats: dict[tuple[str, str], dict[int, tuple[float, float, float]]] = {}
    any_failed = False
    for name, reference in CASES:
        base = load_spec(ROOT / "examples" / f"{name}.yaml")
        model = NumericModel(build_symbolic(base))
        for horizon in horizons:
            for kind, backend in FORMULATIONS:
                if kind == "condensed" and horizon * base.nu > args.max_condensed:
                    rows.append(f"| {name} | {horizon} | {kind} | skipped (N nu = "
                                f"{horizon * base.nu}) | | | | |")
                    print(rows[-1], flush=True)
                    continue
                spec = with_horizon(base, horizon, kind, backend)
                seconds, failed, ws = run(spec, model, ROOT / "examples" / reference,
                                          args.steps)
                us = seconds * 1e6
                any_failed = any_failed or failed > 0
                rows.append(f"| {name} | {horizon} | {kind} | {np.median(us):.1f} | "
                            f"{np.quantile(us, 0.99):.1f} | {us.max():.1f} | {failed} | "
                            f"{ws / 1024:.1f} |")
                print(rows[-1], flush=True)
                stats.setdefault((name, kind), {})[horizon] = (
                    float(np.median(us)), float(np.quantile(us, 0.99)), float(us.max()))
    print()
    print("\n".join(rows))
    print()
    for (name, formulation), by_n in stats.items():
        if len(by_n) < 2:
            continue
        n = np.log(list(by_n))
        t = np.log([value[0] for value in by_n.values()])
        slope = float(np.polyfit(n, t, 1)[0])
        print(f"{name}, {formulation}: median step time grows like N^{slope:.2f} "
              f"(N = {min(by_n)}..{max(by_n)})")
        quadruple = [f"N = {h} -> {4 * h}: {by_n[4 * h][0] / by_n[h][0]:.2f}x"
                     for h in sorted(by_n) if 4 * h in by_n]
        if quadruple:
            print(f"{name}, {formulation}: median at 4N against N (linear growth: 4x): "
                  f"{', '.join(quadruple)}")
    for name, _ in CASES:
        dense = stats.get((name, "condensed"), {})
        sparse = stats.get((name, "sparse"), {})
        for which, label in enumerate(("median", "p99", "max")):
            ratios = [f"N = {h}: {dense[h][which] / sparse[h][which]:.2f}"
                      for h in sorted(dense) if h in sparse]
            if ratios:
                print(f"{name}: condensed / sparse {label}: {', '.join(ratios)}")
    if any_failed:
        print("some closed loops had failed steps (the 'failed' column)")
        raise SystemExit(1)

if __name__ == "__main__":
    main()
