"""Time and RAM of the generated controller per backend, for growing horizons and a larger model.

Runs ``slmpcgen bench`` (``slmpcgen.tools.bench.run_bench``) on the VSA example with horizons 10,
20,
40 and 80, and on the 21-state three-joint chain, for each solver backend, over the first
``--steps`` steps of the reference closed loop; prints a Markdown table and the growth law of
the median and p99 step time in the horizon (least-squares slope of log time on log N).

    python benchmarks/scaling.py [--steps 400]
"""

from __future__ import annotations

import argparse
import math
import re
import tempfile
from pathlib import Path

import numpy as np

from slmpcgen.tools.bench import run_bench

ROOT = Path(__file__).resolve().parent.parent
CASES = (("vsa_reaction_wheel", "vsa_reference_16s.csv", (10, 20, 40, 80)),
         ("vsa_chain3", "vsa_chain3_reference.csv", (20,)))
BACKENDS = ("active_set", "osqp")


def with_horizon(model: str, horizon: int, folder: Path) -> Path:
    text = (ROOT / "examples" / f"{model}.yaml").read_text(encoding="utf-8")
    text, count = re.subn(r"(?m)^(\s*horizon:\s*)\d+", rf"\g<1>{horizon}", text)
    assert count == 1, model
    path = folder / f"{model}.yaml"
    path.write_text(text, encoding="utf-8")
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=400)
    args = parser.parse_args()
    rows = []
    growth: dict[str, list[tuple[int, float, float]]] = {b: [] for b in BACKENDS}
    for model, reference, horizons in CASES:
        for horizon in horizons:
            for backend in BACKENDS:
                with tempfile.TemporaryDirectory() as tmp:
                    path = with_horizon(model, horizon, Path(tmp))
                    result = run_bench(path, ROOT / "examples" / reference, steps=args.steps,
                                       repeat=1, backend=backend)  # type: ignore[arg-type]
                step = next(r for r in result.rows if r.label == "step").seconds
                ref = next(r for r in result.rows if r.label == "reference step").seconds
                ram = result.workspace_bytes + result.solver_bytes
                rows.append(
                    f"| {model} | {horizon} | {backend} | {result.n_var} x {result.n_con} | "
                    f"{ram / 1024:.1f} | {step.median * 1e6:.1f} | {step.p99 * 1e6:.1f} | "
                    f"{step.max * 1e6:.1f} | {result.c_iterations.median:.0f} / "
                    f"{result.c_iterations.max:.0f} | {ref.median * 1e6:.0f} |")
                print(rows[-1], flush=True)
                if model == "vsa_reaction_wheel":
                    growth[backend].append((horizon, step.median, step.p99))
    print()
    print("| model | N | backend | QP (vars x rows) | static RAM [KiB] | step median [us] | "
          "p99 [us] | max [us] | iterations median / max | reference median [us] |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    print()
    for backend, points in growth.items():
        n = np.log([p[0] for p in points])
        for label, column in (("median", 1), ("p99", 2)):
            t = np.log([max(p[column], 1e-9) for p in points])
            slope = float(np.polyfit(n, t, 1)[0])
            print(f"{backend}: {label} step time grows like N^{slope:.2f}"
                  f" ({math.exp(t[-1] - t[0]):.1f}x from N = {points[0][0]} to {points[-1][0]})")


if __name__ == "__main__":
    main()
