"""Shared fixtures: the examples, loaded once per session."""

from __future__ import annotations

import os

# Before numpy loads: multithreaded BLAS makes the reference's small expm and matrix products
# (11 x 11) 50-200x slower on a loaded 2-core machine (measured: 0.7-3 ms instead of 9-17 us).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import shutil
from collections.abc import Iterator
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from slmpcgen.numeric import NumericModel
from slmpcgen.simulate import initial_conditions
from slmpcgen.spec import ModelSpec, load_spec
from slmpcgen.symbolic import build_symbolic

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
EXAMPLE_MODELS = sorted(p.stem for p in EXAMPLES.glob("*.yaml"))


@cache
def example(name: str) -> tuple[ModelSpec, NumericModel]:
    spec = load_spec(EXAMPLES / f"{name}.yaml")
    return spec, NumericModel(build_symbolic(spec))


def random_points(name: str, count: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Seeded points around the example's initial condition: states perturbed by 0.3 (plus
    10% of their size), inputs spread over their bounds (or +-1 where unbounded)."""
    spec, _ = example(name)
    x0, _u0 = initial_conditions(spec)
    rng = np.random.default_rng(seed)
    points = []
    for _ in range(count):
        x = x0 + rng.normal(size=spec.nx) * (0.3 + 0.1 * np.abs(x0))
        u = np.array([rng.uniform(-1.0 if b.lower is None else b.lower,
                                  1.0 if b.upper is None else b.upper)
                      for b in spec.input_bounds])
        points.append((x, u))
    return points


@cache
def reference_closed_loop(name: str, reference_csv: str) -> Any:
    """The numpy reference controller's closed loop on an example (run once per session)."""
    from slmpcgen.reference import ReferenceController
    from slmpcgen.simulate import load_reference, simulate

    spec, model = example(name)
    reference = load_reference(EXAMPLES / reference_csv, spec, None)
    x0, u0 = initial_conditions(spec)
    return simulate(spec, model, ReferenceController(spec, model=model), reference, x0, u0)


def vsa_closed_loop_against_reference(controller: Any) -> tuple[Any, float]:
    """The 16 s VSA closed loop with ``controller`` and its psi-RMSE gap to the reference
    controller's, in degrees."""
    from slmpcgen.simulate import load_reference, simulate

    spec, model = example("vsa_reaction_wheel")
    reference = load_reference(EXAMPLES / "vsa_reference_16s.csv", spec, None)
    x0, u0 = initial_conditions(spec)
    ours = simulate(spec, model, controller, reference, x0, u0)
    theirs = reference_closed_loop("vsa_reaction_wheel", "vsa_reference_16s.csv")
    return ours, abs(float(np.degrees(ours.metrics.rmse[0] - theirs.metrics.rmse[0])))


def build_examples(tmp_path_factory: pytest.TempPathFactory, names: tuple[str, ...],
                   backend: str) -> dict[str, Any]:
    """The examples' generated controllers with ``backend``, compiled and loaded."""
    from slmpcgen.emit import generate
    from slmpcgen.loader import GeneratedController

    out = {}
    for name in names:
        spec, _ = example(name)
        folder = tmp_path_factory.mktemp(name) / spec.name
        generate(spec, folder, backend=backend)  # type: ignore[arg-type]
        out[name] = GeneratedController(folder, folder.parent / "build")
    return out


def defined_symbols(obj: Path) -> list[str]:
    """The global symbols an object file defines (nm), sorted; skips the test without nm."""
    import subprocess

    nm = shutil.which("nm")
    if nm is None:
        pytest.skip("nm not installed")
    out = subprocess.run([nm, "-g", "--defined-only", str(obj)], capture_output=True, text=True,
                         check=True).stdout
    return sorted(line.split()[-1] for line in out.splitlines() if line.strip())


def compilers() -> Iterator[Any]:
    """gcc and clang as test parameters, each skipped where it is not installed."""
    for cc in ("gcc", "clang"):
        yield pytest.param(cc, marks=pytest.mark.skipif(shutil.which(cc) is None,
                                                        reason=f"{cc} not installed"))


@pytest.fixture(params=EXAMPLE_MODELS)
def example_name(request: pytest.FixtureRequest) -> str:
    return str(request.param)
