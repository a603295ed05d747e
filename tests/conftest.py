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

from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec, load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.tools.simulate import initial_conditions

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
EXAMPLE_MODELS = sorted(p.stem for p in EXAMPLES.glob("*.yaml"))
#: The examples whose QP is the condensed one (mpc.formulation auto chooses it): the tests of
#: the condensed stages run on these. The double pendulum at N = 100 is the sparse
#: formulation's example: its condensed Hessian has the condition 2.3e35, its predictions
#: overflow their digits, and tests/test_sparse_formulation.py covers it.
SPARSE_EXAMPLES = ("double_pendulum",)
CONDENSED_EXAMPLES = [name for name in EXAMPLE_MODELS if name not in SPARSE_EXAMPLES]


#: Under CI (``CI`` set, as ``.ci/run`` sets it) every test must run: ``.ci/run`` installs every
#: tool the suite uses, so a test that would skip (a missing compiler, emulator or extra) fails
#: with its reason instead. Outside CI such tests skip, with the reason.
IN_CI = os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")
CI_SKIP = "skipped under CI, where every test must run (.ci/run installs its tools): "


def _skip_reason(report: pytest.CollectReport | pytest.TestReport) -> str:
    longrepr = report.longrepr
    if isinstance(longrepr, tuple) and len(longrepr) == 3:
        return str(longrepr[2])
    return str(longrepr)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[None]:
    outcome = yield
    report: pytest.TestReport = outcome.get_result()  # type: ignore[attr-defined]
    if IN_CI and report.skipped and not hasattr(report, "wasxfail"):
        report.outcome = "failed"
        report.longrepr = CI_SKIP + _skip_reason(report)


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector: pytest.Collector) -> Iterator[None]:
    outcome = yield
    report: pytest.CollectReport = outcome.get_result()  # type: ignore[attr-defined]
    if IN_CI and report.skipped:  # a module-level skip (importorskip, allow_module_level)
        report.outcome = "failed"
        report.longrepr = CI_SKIP + _skip_reason(report)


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
    from slmpcgen.formulations.condensed import ReferenceController
    from slmpcgen.tools.simulate import load_reference, simulate

    spec, model = example(name)
    reference = load_reference(EXAMPLES / reference_csv, spec, None)
    x0, u0 = initial_conditions(spec)
    return simulate(spec, model, ReferenceController(spec, model=model), reference, x0, u0)


#: The xdist group of the tests that use :func:`vsa_comparison`: one worker runs them all, so
#: the 16 s NMPC closed loop (a minute or more of IPOPT) runs once per test session.
VSA_COMPARISON_GROUP = "vsa_comparison"


@cache
def vsa_comparison() -> Any:
    """``run_compare`` of the VSA example on its whole 16 s reference: the generated SLMPC, the
    generated LTV and SQP (K = 3) controllers and the NMPC baseline (run once per worker; its
    users are in the xdist group :data:`VSA_COMPARISON_GROUP`)."""
    from slmpcgen.tools.compare import run_compare

    return run_compare(EXAMPLES / "vsa_reaction_wheel.yaml", EXAMPLES / "vsa_reference_16s.csv")


def vsa_closed_loop_against_reference(controller: Any) -> tuple[Any, float]:
    """The 16 s VSA closed loop with ``controller`` and its psi-RMSE gap to the reference
    controller's, in degrees."""
    from slmpcgen.tools.simulate import load_reference, simulate

    spec, model = example("vsa_reaction_wheel")
    reference = load_reference(EXAMPLES / "vsa_reference_16s.csv", spec, None)
    x0, u0 = initial_conditions(spec)
    ours = simulate(spec, model, controller, reference, x0, u0)
    theirs = reference_closed_loop("vsa_reaction_wheel", "vsa_reference_16s.csv")
    return ours, abs(float(np.degrees(ours.metrics.rmse[0] - theirs.metrics.rmse[0])))


def build_examples(tmp_path_factory: pytest.TempPathFactory, names: tuple[str, ...],
                   backend: str) -> dict[str, Any]:
    """The examples' generated controllers with ``backend``, compiled and loaded."""
    from slmpcgen.codegen.emit import generate
    from slmpcgen.native.loader import GeneratedController

    out = {}
    for name in names:
        spec, _ = example(name)
        folder = tmp_path_factory.mktemp(name) / spec.name
        generate(spec, folder, backend=backend)  # type: ignore[arg-type]
        out[name] = GeneratedController(folder, folder.parent / "build")
    return out


def cartpole_project(pytester: pytest.Pytester) -> pytest.Pytester:
    """``pytester``'s folder as a project holding examples/cartpole.yaml (its own rootdir, no
    other tests): where the pytest plugin's tests run an inner pytest."""
    (pytester.path / "examples").mkdir()
    shutil.copyfile(EXAMPLES / "cartpole.yaml", pytester.path / "examples" / "cartpole.yaml")
    pytester.makeini("[pytest]\n")
    return pytester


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


#: Tolerance of a regenerated reference CSV against the committed one: both hold floats that
#: numpy computed (polynomials of t, np.gradient), whose last bits differ between CPUs (numpy's
#: power and SIMD paths: ``s**3`` is not ``s*s*s`` on every machine). The values are of order 1
#: (rad, m, rad/s); a few ulps amplified by np.gradient's 1/dt = 100 stay below 1e-13, while any
#: change of a script's motion changes values by far more than 1e-9.
CSV_RTOL = 1e-12
CSV_ATOL = 1e-12


def csv_mismatch(ours: str, committed: str, rtol: float = CSV_RTOL,
                 atol: float = CSV_ATOL) -> str | None:
    """Why the CSV text ``ours`` is not ``committed`` (None when it is): the header and the
    number of rows and fields must be equal, every field equal as a float within
    ``atol + rtol * |committed|``."""
    a, b = ours.splitlines(), committed.splitlines()
    if not a or not b or a[0] != b[0]:
        return f"headers differ: {a[:1]} != {b[:1]}"
    if len(a) != len(b):
        return f"{len(a) - 1} rows, the committed file has {len(b) - 1}"
    for row, (line_a, line_b) in enumerate(zip(a[1:], b[1:]), start=2):
        fa, fb = line_a.split(","), line_b.split(",")
        if len(fa) != len(fb):
            return f"line {row}: {len(fa)} fields, the committed file has {len(fb)}"
        va, vb = np.array(fa, dtype=float), np.array(fb, dtype=float)
        bad = ~(np.abs(va - vb) <= atol + rtol * np.abs(vb))
        if bad.any():
            k = int(np.argmax(bad))
            return f"line {row}, field {k + 1}: {fa[k]} != {fb[k]}"
    return None


def shifted_csv(text: str, ulps: int = 1, row: int | None = None, by: float = 0.0) -> str:
    """``text`` with every float moved by ``ulps`` ulps (away from zero, so zeros too), as
    another CPU's numpy might write it; with ``row`` (1 = the first data row), that row's last
    field also moved by ``by``."""
    lines = text.splitlines()
    out = [lines[0]]
    for k, line in enumerate(lines[1:], start=1):
        values = np.array(line.split(","), dtype=float)
        for _ in range(ulps):
            values = np.nextafter(values, np.where(values < 0, -np.inf, np.inf))
        if k == row:
            values[-1] += by
        out.append(",".join(repr(float(v)) for v in values))
    return "\n".join(out) + "\n"


@pytest.fixture(params=CONDENSED_EXAMPLES)
def example_name(request: pytest.FixtureRequest) -> str:
    return str(request.param)
