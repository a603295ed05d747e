"""Step time of the condensed and the sparse formulation for growing horizons: the growth law.

For the VSA example and the 21-state three-joint chain, horizons 10, 20, 40, 80 and 160, each
formulation (condensed: the ``active_set`` backend; sparse: ``ipm``) is generated, compiled
(the loader's flags, -O2) and run in a closed loop on the first ``--steps`` steps of the
model's reference with the generated C as the controller; the step times are measured around
``<name>_step`` through cffi (a few microseconds of call overhead included, the same on both
sides), both formulations in the same run. Prints a Markdown table, the growth exponent of the
median step time in N (least-squares slope of log time on log N) and the ratio of the two
formulations at each N.

    python benchmarks/formulation_scaling.py [--steps 100] [--horizons 10,20,40,80,160]

A condensed case whose dense QP would exceed ``--max-condensed`` variables is skipped (its
Cholesky alone is (N nu)^3 / 3 flops per step: 1e8 at N nu = 960).
"""

from __future__ import annotations

import argparse
import os
import tempfile
from dataclasses import replace
from pathlib import Path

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
FORMULATIONS = (("condensed", "active_set"), ("sparse", "ipm"))


def with_horizon(spec: ModelSpec, horizon: int, kind: str, backend: str) -> ModelSpec:
    mpc = replace(spec.mpc, horizon=horizon, formulation=kind, auto_formulation=False)
    return replace(spec, mpc=mpc, solver=replace(spec.solver, backend=backend))


def run(spec: ModelSpec, model: NumericModel, reference_csv: Path, steps: int
        ) -> tuple[np.ndarray, int, int]:
    """Step times [s] of the C closed loop, the failed steps and the workspace bytes."""
    duration = (steps - 1) * spec.mpc.sample_time
    reference = load_reference(reference_csv, spec, duration)
    x0, u0 = initial_conditions(spec)
    with tempfile.TemporaryDirectory() as tmp:
        made = generate(spec, Path(tmp) / spec.name)
        controller = GeneratedController(made.folder, Path(tmp) / "build")
        result = simulate(spec, model, controller, reference, x0, u0)
    return np.asarray(result.step_seconds), result.metrics.failures, made.workspace_bytes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--horizons", default="10,20,40,80,160")
    parser.add_argument("--max-condensed", type=int, default=500,
                        help="largest N * nu of a condensed case (default 500)")
    args = parser.parse_args()
    horizons = [int(h) for h in args.horizons.split(",")]
    rows = ["| model | N | formulation | step median [us] | p99 [us] | max [us] | failed | "
            "workspace [KiB] |", "|---|---|---|---|---|---|---|---|"]
    medians: dict[tuple[str, str], list[tuple[int, float]]] = {}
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
                rows.append(f"| {name} | {horizon} | {kind} | {np.median(us):.1f} | "
                            f"{np.quantile(us, 0.99):.1f} | {us.max():.1f} | {failed} | "
                            f"{ws / 1024:.1f} |")
                print(rows[-1], flush=True)
                medians.setdefault((name, kind), []).append((horizon, float(np.median(us))))
    print()
    print("\n".join(rows))
    print()
    for (name, kind), points in medians.items():
        if len(points) < 2:
            continue
        n = np.log([p[0] for p in points])
        t = np.log([p[1] for p in points])
        slope = float(np.polyfit(n, t, 1)[0])
        print(f"{name}, {kind}: median step time grows like N^{slope:.2f} "
              f"(N = {points[0][0]}..{points[-1][0]})")
    for name, _ in CASES:
        dense = dict(medians.get((name, "condensed"), []))
        sparse = dict(medians.get((name, "sparse"), []))
        ratios = [f"N = {n}: {dense[n] / sparse[n]:.2f}" for n in sorted(dense) if n in sparse]
        if ratios:
            print(f"{name}: condensed / sparse median: {', '.join(ratios)}")


if __name__ == "__main__":
    main()
