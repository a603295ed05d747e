"""Property tests: random small models, the generated C against the numpy reference.

:func:`model_strategies.random_models` draws valid model files (1-6 states, 1-3 inputs,
polynomial and trigonometric dynamics, mass matrices, definitions, feed-through outputs, state,
definition and output constraints, input bounds, both backends). For each one the generated C
is compiled and checked stage by stage with :mod:`slmpcgen.tools.validate`'s own checks (dynamics,
linearization, discretization, QP, solver, each at ``box`` and ``near`` points with the stage
tolerances of :data:`slmpcgen.tools.validate.TOLERANCES`), then its solved increments are compared
with the exact minimizer of the QP it solved, found by a second solver (OSQP polished at
:data:`ORACLE_EPS`) and certified by its KKT residuals: the active-set backend to rounding, the
OSQP backend within the distance OSQP's termination test allows.

Mutated files (a value replaced, an entry deleted or renamed, a character changed, the text
cut short, a line repeated) must be accepted or refused with a
:class:`~slmpcgen.errors.ModelFileError`, never crash the loader, the symbolic stage or the
generator with another exception; files with one known defect must be refused naming its key.

:data:`FOUND` keeps the models these properties found failing, shrunk to a few lines, as
plain tests.

Hypothesis runs derandomized, without an example database and without deadlines: every run
draws the same examples, and a C compile takes about a second.
"""

from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import hypothesis
import numpy as np
import osqp
import pytest
import scipy.sparse as sparse
from hypothesis import HealthCheck, event, given, note, settings
from hypothesis import strategies as st
from model_strategies import RandomModel, model_text, random_models

from slmpcgen.arrays import Array
from slmpcgen.backends.ipm import qp_scale
from slmpcgen.backends.qp_dense import QpStatus, kkt, solve_qp_dual
from slmpcgen.backends.riccati_ipm import ipm_settings
from slmpcgen.codegen.emit import generate
from slmpcgen.errors import ModelFileError, SlmpcgenError
from slmpcgen.formulations.condensed import OSQP_INFTY
from slmpcgen.formulations.stages import CondensedQP
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.validate import (
    SAME_ALGORITHM_FAILS,
    STAGES,
    TOO_FEW_FEASIBLE,
    Point,
    Report,
    Subject,
    format_report,
    run_all,
    sample_points,
    tolerances,
)

#: Random models compiled and checked: about 1.3 s each on two cores (compile ~0.9 s).
EXAMPLES = 40
#: Points per class (box, near) of every stage check.
POINTS = 8
#: The second solver: OSQP at this eps with polishing (:func:`exact_minimizer`), its answer
#: certified by KKT residuals (:func:`slmpcgen.backends.qp_dense.kkt`, relative) of at most
#: :data:`ORACLE_KKT`. Measured on these QPs: at most 1.2e-10.
ORACLE_EPS = 1.0e-10
ORACLE_KKT = 1.0e-9
#: The active-set solution ``du`` and the exact minimizer ``x*`` of the same QP: ``(du - x*)' P
#: (du - x*)`` (the error in the QP's own metric, blind to the flat directions along which two
#: exact solutions may differ) at most this times ``max(1, x*' P x*)``. Both are exact up to
#: KKT residuals of 1e-9; measured: at most 5e-18 absolute. A wrong active set is off by the
#: order of the objective itself.
ACTIVE_SET_P_ERROR = 1.0e-12
#: A certified minimizer whose relative primal residual is at most this proves the QP
#: feasible well beyond rounding: the active-set C must not declare it infeasible (its own
#: feasibility tolerance is 1024 eps = 2.3e-13, relative).
FEASIBLE = 1.0e-12

PROPERTY = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
                    print_blob=False)


# --------------------------------------------------------------------------- helpers


def write_model(folder: Path, model: RandomModel) -> Path:
    path = folder / f"{model.data['name']}.yaml"
    path.write_text(model.text, encoding="utf-8")
    return path


def c_qp(subject: Subject, p: Point) -> CondensedQP:
    """The QP the C step solves at ``p``: its own linearize, discretize and condense."""
    subject.c.linearize(p.x, p.u)
    subject.c.discretize()
    return subject.c.condense(p.x, p.preview, subject.p_mask, subject.a_mask)


def workspace_array(c: GeneratedController, name: str, n: int) -> Array:
    """``ws-><name>[0..n)`` of the controller's workspace."""
    return np.frombuffer(c.c.ffi.buffer(getattr(c.ws, name)), dtype=np.float64)[:n].copy()


def osqp_dual(c: GeneratedController, m: int) -> Array:
    """The multipliers ``y`` of the C's last OSQP solve: OSQP's generated solution array
    ``<prefix>_osqp_sol_y`` (a global of the extension; the workspace holds only ``du``).
    A QP without rows has none (OSQP then generates no ``y``)."""
    if m == 0:
        return np.zeros(0)
    lib = ctypes.CDLL(str(c.c.path))
    return np.array((ctypes.c_double * m).in_dll(lib, f"{c.prefix}_osqp_sol_y"))


@dataclass(frozen=True)
class Minimizer:
    """An exact minimizer of a QP, certified by its KKT residuals: ``x*``, ``y*`` (OSQP's sign
    convention), who found it and the relative primal residual."""

    x: Array
    y: Array
    found_by: str
    primal: float


def exact_minimizer(qp: CondensedQP) -> Minimizer | None:
    """The second solver: OSQP at :data:`ORACLE_EPS`, polished, and the numpy active-set
    solver; of their answers whose KKT residuals (:func:`slmpcgen.backends.qp_dense.kkt`) are
    at most :data:`ORACLE_KKT` (necessary and sufficient for a convex QP, so the certificate
    does not depend on who found the point) the one with the smaller residuals. Both are
    needed: OSQP's infeasibility test, at its default 1e-4, misfires on some feasible, badly
    conditioned QPs (measured, with the active-set solution feasible to 1e-19 and KKT to
    5e-14), and its polished point is exact only to its polishing's regularization (on random
    models with soft constraints: stationarity 1.5e-10 to 2.6e-10, where the active-set
    solution's is 1e-21; the active-set C and the oracle then differed by 1e-11 in ``P``'s
    metric, all of it OSQP's). ``None`` when neither gives a certified solution (an
    infeasible QP)."""
    solver = osqp.OSQP()
    solver.setup(sparse.csc_matrix(np.triu(qp.P)), qp.q, sparse.csc_matrix(qp.A),
                 np.maximum(qp.l, -OSQP_INFTY), np.minimum(qp.u, OSQP_INFTY),
                 eps_abs=ORACLE_EPS, eps_rel=ORACLE_EPS, max_iter=20_000, polishing=True,
                 verbose=False)
    result = solver.solve(raise_error=False)
    found: list[tuple[float, Minimizer]] = []

    def certify(name: str, x: Array, y: Array) -> None:
        r = kkt(qp.P, qp.q, qp.A, qp.l, qp.u, x, y)
        worst = max(r.primal, r.dual_sign, r.complementarity, r.stationarity)
        if worst <= ORACLE_KKT:
            found.append((worst, Minimizer(x, y, name, r.primal)))

    if str(result.info.status) == "solved":
        certify("OSQP", np.asarray(result.x, dtype=float), np.asarray(result.y, dtype=float))
    twin = solve_qp_dual(qp.P, qp.q, qp.A, qp.l, qp.u, max_iter=100_000)
    if twin.status == QpStatus.OK:
        certify("the numpy active-set solver", twin.x, twin.y)
    return min(found, key=lambda pair: pair[0])[1] if found else None


#: OSQP's ``y_i`` of a row whose side is not active is zero only up to rounding (its update
#: ``y + rho (x - z)`` cancels; measured: -3.8e-25 on a row without a lower bound): entries
#: below this times ``max(1, ||y||_inf)`` are taken as zero, which changes the dual residual by
#: at most ``||A_i|| 1e-12``, far below any ``eps_abs`` (>= 1e-6 here).
Y_ROUNDING = 1.0e-12


def osqp_termination(qp: CondensedQP, x: Array, y: Array, eps_abs: float,
                     eps_rel: float) -> tuple[Array, float, float, float, float]:
    """OSQP's termination test on ``(x, y)``: ``(y, r_p, eps_p, r_d, eps_d)``, the residuals
    and thresholds in the infinity norm, ``y`` with its rounding-level entries set to zero
    (:data:`Y_ROUNDING`; the residuals are those of this ``y``).

    OSQP's iterates keep ``y`` in the normal cone of the bounds at its ``z``, so ``z`` is fixed
    by ``y`` (the upper bound where ``y_i > 0``, the lower where ``y_i < 0``) and free
    elsewhere, where the closest point to ``(Ax)_i`` is the best choice: the primal residual
    computed with this ``z`` is at most OSQP's own.
    """
    scale = max(1.0, float(np.max(np.abs(y), initial=0.0)))
    y = np.where(np.abs(y) <= Y_ROUNDING * scale, 0.0, y)
    ax = qp.A @ x
    lower, upper = np.maximum(qp.l, -OSQP_INFTY), np.minimum(qp.u, OSQP_INFTY)
    z = np.where(y > 0, upper, np.where(y < 0, lower, np.clip(ax, lower, upper)))
    px, aty = qp.P @ x, qp.A.T @ y
    inf = float("inf")

    def norm(v: Array) -> float:
        return float(np.linalg.norm(v, inf)) if v.size else 0.0

    r_p, r_d = norm(ax - z), norm(px + qp.q + aty)
    eps_p = eps_abs + eps_rel * max(norm(ax), norm(z))
    eps_d = eps_abs + eps_rel * max(norm(px), norm(aty), norm(qp.q))
    return y, r_p, eps_p, r_d, eps_d


def check_against_exact_minimizer(subject: Subject, points: tuple[Point, ...]) -> list[str]:
    """The C step's increments ``du`` against the exact minimizer of the QP it solved.

    ``active_set`` (exact): "solved" only where a certified minimizer exists, never
    ``err_solver`` where one proves the QP feasible (:data:`FEASIBLE`), and
    ``(du - x*)' P (du - x*) <= ACTIVE_SET_P_ERROR max(1, x*' P x*)``.

    ``osqp`` (ADMM to ``eps_abs``, ``eps_rel``): the C's ``(du, y)`` passes OSQP's termination
    test on the QP (checked here in numpy), and therefore lies as close to ``x*`` as that test
    allows. With ``r_d = P du + q + A'y``, ``r_p = A du - z``, ``y`` in the normal cone at
    ``z`` and ``y*`` at ``A x*``, ``e = du - x*`` satisfies ``e'Pe = e'r_d - (Ae)'(y - y*)
    <= ||e|| ||r_d|| + ||r_p|| ||y - y*||`` (the cross term ``(z - Ax*)'(y - y*) >= 0``), and
    ``||e||^2 <= e'Pe / mu`` with ``mu`` the smallest eigenvalue of ``P`` (``>= min R > 0``):
    ``sqrt(e'Pe) <= (a + sqrt(a^2 + 4b)) / 2``, ``a = sqrt(n) eps_d / sqrt(mu)``, ``b =
    sqrt(m) eps_p ||y - y*||``, the eps being the test's thresholds. A margin of 1e-9 of the
    objective's scale covers the second solver's own error.

    Must run after :func:`slmpcgen.tools.validate.run_all`: a C step moves the C's OSQP (its adapted
    step size) on without validate's mirror of it.
    """
    c, spec, layout = subject.c, subject.spec, subject.layout
    problems = []
    for p in points:
        if subject.sparse:
            problems += _sparse_against_exact_minimizer(subject, p)
            continue
        qp = c_qp(subject, p)
        c.reset(p.u)
        step = c.step(p.x, p.preview)
        du = workspace_array(c, "du", layout.n_var)
        exact = exact_minimizer(qp)
        found = "none" if exact is None else exact.found_by
        event(f"near QP: C {step.status}, certified minimizer by {found}")
        where = f"point {p.index} ({c.backend}, C {step.status}, certified minimizer: {found})"
        if c.backend == "active_set":
            if step.status == "warn_not_solved":
                continue  # max_iter reached: the iterate is not a solution (checked by validate)
            if step.status == "solved" and exact is None:
                problems.append(f"{where}: no solver certifies a solution of this QP")
            if step.status != "solved" and exact is not None and exact.primal <= FEASIBLE:
                problems.append(f"{where}: the C gives up on a QP with a solution (primal "
                                f"residual {exact.primal:.1e})")
            if step.status != "solved" or exact is None:
                continue
            e = du - exact.x
            error, scale = float(e @ qp.P @ e), max(1.0, float(exact.x @ qp.P @ exact.x))
            event(f"active_set: e'Pe / scale in {_decade(error / scale)}")
            if not error <= ACTIVE_SET_P_ERROR * scale:
                problems.append(f"{where}: (du - x*)'P(du - x*) = {error:.3e} > "
                                f"{ACTIVE_SET_P_ERROR:g} * {scale:.3e}")
            continue
        if step.status != "solved":
            continue  # OSQP stopped at max_iter or declared infeasibility: nothing is promised
        y, r_p, eps_p, r_d, eps_d = osqp_termination(qp, du, osqp_dual(c, layout.n_con),
                                                     spec.solver.eps_abs, spec.solver.eps_rel)
        # 1e-12 of the residuals' scale: numpy and C round the sums differently
        if not (r_p <= eps_p * (1 + 1e-12) and r_d <= eps_d * (1 + 1e-12)):
            problems.append(f"{where}: OSQP's termination test fails: primal {r_p:.3e} "
                            f"(eps {eps_p:.3e}), dual {r_d:.3e} (eps {eps_d:.3e})")
            continue
        if exact is None:
            continue  # eps-feasible for a QP without an exact solution: no x* to compare
        mu = float(np.linalg.eigvalsh(qp.P)[0])
        n, m = layout.n_var, layout.n_con
        a = math.sqrt(n) * eps_d / math.sqrt(mu)
        b = math.sqrt(m) * eps_p * float(np.linalg.norm(y - exact.y))
        allowed = ((a + math.sqrt(a * a + 4 * b)) / 2) ** 2
        e = du - exact.x
        error, scale = float(e @ qp.P @ e), max(1.0, float(exact.x @ qp.P @ exact.x))
        event(f"osqp: e'Pe / bound in {_decade(error / max(allowed, 1e-300))}")
        if not error <= allowed + 1e-9 * scale:
            problems.append(f"{where}: (du - x*)'P(du - x*) = {error:.3e} > {allowed:.3e}, the "
                            "bound OSQP's termination test implies")
    return problems


def _sparse_against_exact_minimizer(subject: Subject, p: Point) -> list[str]:
    """``ipm`` (the sparse formulation): where the C step says solved, its increments minimize
    the condensed QP of the numpy reference (the same QP: tests/test_sparse_formulation.py)
    to the stopping test's bound, ``(du - x*)'P(du - x*) <= 2 (f(du) - f(x*)) <= 2 tol scale``
    (the duality gap the method stops at, scale as it computes it), with 10x for the rounding
    of the C's own QP and 1e-9 of the objective's scale for the second solver; ``err_solver``
    only where no solver certifies a solution."""
    c, layout = subject.c, subject.layout
    subject.reference.reset(p.u)
    *_, qp = subject.reference.build_qp(p.x, p.preview)
    subject.sparse_reference.reset(p.u)
    stages = subject.sparse_reference.build_qp(p.x, p.preview)[2]
    c.reset(p.u)
    step = c.step(p.x, p.preview)
    du = workspace_array(c, "du", layout.n_var)
    exact = exact_minimizer(qp)
    where = f"point {p.index} (ipm, C {step.status}, certified minimizer: " \
            f"{'none' if exact is None else exact.found_by})"
    event(f"near QP: C {step.status} (ipm)")
    if step.status == "solved" and exact is None:
        return [f"{where}: no solver certifies a solution of this QP"]
    if step.status != "solved" or exact is None:
        return []
    e = du - exact.x
    error, scale = float(e @ qp.P @ e), max(1.0, float(exact.x @ qp.P @ exact.x))
    tol = ipm_settings("double").tol * qp_scale(stages)
    event(f"ipm: e'Pe / scale in {_decade(error / scale)}")
    if not error <= 20 * tol + 1e-9 * scale:
        return [f"{where}: (du - x*)'P(du - x*) = {error:.3e} > 2 * 10 * {tol:.3e}"]
    return []


def _decade(value: float) -> str:
    """``1e-3..1e-2`` for 0.005: a coarse bin for hypothesis statistics."""
    if value <= 0:
        return "0"
    k = math.floor(math.log10(value))
    return f"1e{k}..1e{k + 1}"


# --------------------------------------------------------------------------- the C


#: The random models are checked in SHARDS tests of EXAMPLES // SHARDS models each, hypothesis
#: seeded by the shard (reproducible: no database, a fixed seed), so that pytest-xdist spreads
#: the compilations over the cores instead of one test running them all in a row.
SHARDS = 4


@pytest.mark.parametrize("shard", range(SHARDS))
def test_generated_c_equals_the_reference_stage_by_stage(
        tmp_path_factory: pytest.TempPathFactory, shard: int) -> None:
    """Every stage of the C equals the reference within validate's tolerances, at ``box`` and
    ``near`` points, and the solved increments are the QP's minimizer (to the solver's
    accuracy). A fresh folder per example: its path is part of the extension's name, so every
    example compiles and loads a library of its own (the OSQP backend's solver is one static
    object per library)."""

    @hypothesis.seed(shard)
    @settings(PROPERTY, max_examples=EXAMPLES // SHARDS, derandomize=False,
              phases=[hypothesis.Phase.generate])
    @given(model=random_models(), seed=st.integers(0, 2**16 - 1))
    def check(model: RandomModel, seed: int) -> None:
        check_stage_by_stage(tmp_path_factory, model, seed)

    check()


def check_stage_by_stage(tmp_path_factory: pytest.TempPathFactory, model: RandomModel,
                         seed: int) -> None:
    """One random model: see test_generated_c_equals_the_reference_stage_by_stage."""
    note(model.text)
    for feature in model.features:
        event(feature)
    folder = tmp_path_factory.mktemp("model")
    spec = load_spec(write_model(folder, model))  # the strategy draws valid files only
    numeric = NumericModel(build_symbolic(spec))
    generate(spec, folder / spec.name)
    assert spec.solver.backend == model.backend
    subject = Subject(spec, GeneratedController(folder / spec.name, folder / "build"), numeric)

    checks = run_all(subject, POINTS, seed)
    report = format_report(Report(spec, "", POINTS, seed, tolerances(), checks, None))
    note(report)
    assert [c.stage for c in checks] == [s for s in STAGES for _ in range(2)]
    # The property is that the C is the reference stage by stage and its solver is its
    # algorithm. Validate also fails the solver stage of a model whose QPs are infeasible
    # around its operating point (a random equality constraint on a state that starts off it)
    # or degenerate for the algorithm (an equality constraint whose gradient vanishes at the
    # point: OSQP in Python declares it infeasible too): the controller does not solve there,
    # which the user must hear, and the C is still right.
    degenerate = [c for c in checks if c.stage == "solver" and not c.passed and c.problems
                  and all(SAME_ALGORITHM_FAILS in problem or TOO_FEW_FEASIBLE in problem
                          for problem in c.problems)]
    for c in degenerate:
        event(f"solver stage ({c.point_class}): degenerate QPs for the algorithm")
    assert all(c.passed or c in degenerate for c in checks), report
    assert all(not c.skipped and (c.points == POINTS or c in degenerate) for c in checks), report
    for c in checks:
        if c.stage == "solver":
            for status in c.statuses:
                event(f"solver stage ({c.point_class}): {status}")

    near = sample_points(spec, numeric, POINTS, seed, "near")
    problems = check_against_exact_minimizer(subject, near)
    assert not problems, "\n".join(problems)


# --------------------------------------------------------------------------- found models


#: One state, one input: what the models below add to it.
_BASE = """\
name: {name}
states: [q]
inputs: [f]
dynamics:
  q: -0.2*q + 0.1*f
outputs:
  q: q
{extra}mpc:
  sample_time: 0.05
  horizon: 2
  output_weights: [1.0]
  input_rate_weights: [0.01]
"""

#: Minimal models the property test found failing (shrunk by hand), with the backend and the
#: validate seed that show it. Every one is a valid model file (``slmpcgen check`` passes).
FOUND = {
    # no constraint and no bounded input, so the QP has no rows: the C does not compile
    # (active_set: -Warray-bounds in <name>_condense.c at N = 2, unused `ws` in <name>_solver.c
    # otherwise); osqp refuses to generate ("OSQP's generated A holds none entries")
    "no QP rows, active_set": (_BASE.format(name="plant", extra=""), "active_set", 0),
    "no QP rows, osqp": (_BASE.format(name="plant", extra=""), "osqp", 0),
    # constraints but no bounded input: the unreachable input-bound loop of
    # <name>_condense.c writes l[N * NG + i] (-Warray-bounds, both backends)
    "no bounded input": (_BASE.format(name="plant", extra="constraints:\n  q: [-1, 1]\n"),
                         "osqp", 0),
    # bounded inputs but no constraint: `ws` unused in <name>_row and <name>_product
    "no constraint, active_set": (_BASE.format(name="plant",
                                               extra="input_bounds:\n  f: [-1, 1]\n"),
                                  "active_set", 0),
    # degenerate QPs: E depends on the inputs only, so its rows at the horizon's steps are
    # nested sums of the same increments and, where the later increments vanish, active and
    # linearly dependent together. The active-set C keeps a row at a zero multiplier that
    # its numpy twin drops (or the reverse): iteration counts 1-3 apart (box seed 0: 22 in C,
    # 21 in the twin), the first inputs equal to 3e-14; validate's solver stage fails on the
    # iteration count. (Found as a 2-constraint, 3-bound model; shrunk by hand.)
    "degenerate QP": ("""\
name: flt
states: [S]
inputs: [alpha, theta, O]
definitions:
  E: 1.6*sin(0.8*alpha + -0.8) + -0.4*cos(theta)
dynamics:
  S: -0.7*S + 2.0*cos(E) + -0.2*S**3 + -1.2*theta
outputs:
  E: E
constraints:
  E: [-1.0, null]
input_bounds:
  theta: [-1.2, 1.6]
mpc:
  sample_time: 0.025
  horizon: 5
  output_weights: [100.0]
  input_rate_weights: [1.0, 0.001, 0.1]
""", "active_set", 0),
}


@pytest.mark.parametrize("case", FOUND)
def test_found_models_build_and_validate(tmp_path: Path, case: str) -> None:
    """Each model the property test found failing builds, and validates at 8 points."""
    text, backend, seed = FOUND[case]
    path = tmp_path / "model.yaml"
    path.write_text(text, encoding="utf-8")
    spec = load_spec(path)
    numeric = NumericModel(build_symbolic(spec))
    generate(spec, tmp_path / spec.name, backend=backend)  # type: ignore[arg-type]
    subject = Subject(spec, GeneratedController(tmp_path / spec.name, tmp_path / "build"),
                      numeric)
    checks = run_all(subject, POINTS, seed)
    report = format_report(Report(spec, "", POINTS, seed, tolerances(), checks, None))
    assert all(c.passed for c in checks), report


def test_model_undefined_at_the_initial_state_is_no_crash(tmp_path: Path) -> None:
    """The osqp backend seeds OSQP with the QP at the ``simulation`` initial state. A model
    undefined there (``1/q`` at ``q = 0``, which ``check`` cannot see, as documented) is
    refused with an SlmpcgenError (one line, exit 2) naming the initial state, not OSQP's own
    exception.
    Found by the mutation property test (``0.**q`` at ``q = -0.2``; a constant 1e55)."""
    path = tmp_path / "model.yaml"
    path.write_text(_BASE.format(name="plant", extra="input_bounds:\n  f: [-1, 1]\n")
                    .replace("q: -0.2*q + 0.1*f", "q: 1/q + f"), encoding="utf-8")
    spec = load_spec(path)
    with pytest.raises(SlmpcgenError) as caught:
        generate(spec, tmp_path / spec.name, backend="osqp")
    assert "\n" not in str(caught.value), str(caught.value)
    assert "initial state" in str(caught.value) and "not finite" in str(caught.value)


# --------------------------------------------------------------------------- mutated files


#: Values put where a model file has something else: wrong types, non-finite numbers, names
#: that are refused, expressions outside the grammar or undefined.
JUNK = st.one_of(
    st.none(), st.booleans(), st.integers(-3, 3), st.integers(2**53, 2**1100),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
    st.sampled_from(["1/0", "sqrt(-1)", "log(0)", "acos(2)", "q**70", "__import__('os')",
                     "a if b else c", "q % 2", "q ^ 2", "2x", "", "pi", "int", "slmpc_q",
                     "lambda", "exp(1e6)", "1e309", "sin(q, q)", "atan2(q)", "((((q))))",
                     "-" * 300 + "q", "on", "x[0]", "'q'", "q\n  bad: 1", "q: 1"]),
    st.lists(st.sampled_from(["q", "0.5", "1", "on"]), max_size=3),
    st.dictionaries(st.sampled_from(["q", "states", "horizon", "1"]),
                    st.sampled_from(["q", "1", "[1, 2]"]), max_size=2),
)


#: Keys put where a mapping has another: refused kinds of keys, taken names, text.
KEYS = st.one_of(st.booleans(), st.integers(-3, 3), st.text(max_size=8),
                 st.sampled_from(["on", "1e3", "int", "slmpc_k", "states", "q q", "x[0]"]))


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every entry of a nested dict/list, as the key path to it."""
    out = []
    items = node.items() if isinstance(node, dict) else \
        enumerate(node) if isinstance(node, list) else ()
    for key, value in items:
        out.append((*prefix, key))
        out.extend(_paths(value, (*prefix, key)))
    return out


def _parent(data: Any, path: tuple[Any, ...]) -> Any:
    for key in path[:-1]:
        data = data[key]
    return data


#: The mutations of :func:`mutated_texts`.
MUTATIONS = ("replace", "delete", "rename", "character", "truncate", "duplicate line")


@st.composite
def mutated_texts(draw: st.DrawFn, action: str) -> tuple[str, str]:
    """A random valid model file with one mutation (one of :data:`MUTATIONS`): ``(what was
    done, the file's text)``."""
    model = draw(random_models())
    data = model.data
    if action in ("character", "truncate", "duplicate line"):
        text = model.text
        if action == "duplicate line":
            lines = text.splitlines(keepends=True)
            i = draw(st.integers(0, len(lines) - 1))
            return f"line {i} repeated", "".join(lines[:i + 1] + lines[i:])
        i = draw(st.integers(0, len(text) - 1))
        if action == "truncate":
            return f"cut at {i}", text[:i]
        c = draw(st.sampled_from([*":-[]{}'\"#&*!|>%@`,? \t\n\x07", "\u03c0", "\x00"]))
        return f"character {i} -> {c!r}", text[:i] + c + text[i + 1:]
    path = draw(st.sampled_from(_paths(data)))
    parent = _parent(data, path)
    key = path[-1]
    if action == "replace":
        parent[key] = draw(JUNK)
    elif action == "delete":
        del parent[key]
    elif isinstance(parent, dict):  # rename a key, in place
        new = draw(st.one_of(KEYS, st.sampled_from(list(data))))
        items = list(parent.items())
        parent.clear()
        parent.update({(new if k == key else k): v for k, v in items})
    else:
        parent.append(parent[key])  # a list item twice
    return f"{action} {'.'.join(map(str, path))}", model_text(data)


def _outcome(path: Path) -> str:
    """Load, build the symbolic model and generate the C of a file: ``"accepted"`` or
    ``"refused"`` (a :class:`ModelFileError`, checked to name the file in one line); any other
    exception escapes."""
    try:
        spec = load_spec(path)
        build_symbolic(spec)
    except ModelFileError as exc:
        assert exc.file == str(path) and "\n" not in str(exc), str(exc)
        return "refused"
    try:
        generate(spec, path.parent / spec.name)
    except SlmpcgenError as exc:  # e.g. a model name that clashes with OSQP's symbols
        event(f"generator refused: {type(exc).__name__}")
    return "accepted"


@pytest.mark.parametrize("action", MUTATIONS)
def test_mutated_files_are_accepted_or_refused_with_a_model_file_error(
        tmp_path_factory: pytest.TempPathFactory, action: str) -> None:
    """Whatever one mutation does to a valid file, the loader, the symbolic stage and the
    generator accept it or refuse it with a ModelFileError; no other exception escapes."""

    @settings(PROPERTY, max_examples=25)
    @given(mutation=mutated_texts(action))
    def run(mutation: tuple[str, str]) -> None:
        mutated(tmp_path_factory, mutation)

    run()


def mutated(tmp_path_factory: pytest.TempPathFactory, mutation: tuple[str, str]) -> None:
    what, text = mutation
    note(what)
    note(text)
    path = tmp_path_factory.mktemp("mutated") / "model.yaml"
    path.write_text(text, encoding="utf-8")
    event(f"{what.split()[0]}: {_outcome(path)}")


def _invalid(data: dict[str, Any], kind: str, draw: st.DrawFn) -> str:
    """Make ``data`` invalid in one way (``kind``); returns the key the error must name."""
    states, inputs = data["states"], data["inputs"]
    state = draw(st.sampled_from(states))
    if kind == "missing key":
        key = draw(st.sampled_from(("name", "states", "inputs", "dynamics", "outputs", "mpc")))
        del data[key]
        return key
    if kind == "unknown key":
        data["extra"] = 1
        return "extra"
    if kind == "missing dynamics":
        del data["dynamics"][state]
        return "dynamics"
    if kind == "dynamics of a non-state":
        data["dynamics"]["notastate"] = "0"
        return "dynamics.notastate"
    if kind in ("undeclared name", "division by zero", "outside the domain", "grammar"):
        data["dynamics"][state] += {"undeclared name": " + undeclared_q",
                                    "division by zero": " + 1/0",
                                    "outside the domain": " + sqrt(-1)",
                                    "grammar": f" + ({state} if {state} else 1)"}[kind]
        return f"dynamics.{state}"
    if kind == "output weights":
        data["mpc"]["output_weights"].append(1.0)
        return "mpc.output_weights"
    if kind == "zero rate weight":
        data["mpc"]["input_rate_weights"][0] = 0.0
        return "mpc.input_rate_weights[0]"
    if kind == "horizon":
        data["mpc"]["horizon"] = draw(st.sampled_from((0, -1, 1001, 2.0, "2")))
        return "mpc.horizon"
    if kind == "sample time":
        data["mpc"]["sample_time"] = draw(st.sampled_from((0.0, -0.01, "0.01", None)))
        return "mpc.sample_time"
    if kind in ("min > max", "both sides null", "expression as a bound"):
        bound = {"min > max": [1.0, -1.0], "both sides null": [None, None],
                 "expression as a bound": ["-pi", 1.0]}[kind]
        section = draw(st.sampled_from(("constraints", "input_bounds")))
        name = state if section == "constraints" else draw(st.sampled_from(inputs))
        data.setdefault(section, {})[name] = bound
        return f"{section}.{name}"
    if kind == "constraint on an input":
        name = draw(st.sampled_from(inputs))
        data.setdefault("constraints", {})[name] = [-1.0, 1.0]
        return f"constraints.{name}"
    if kind == "C keyword":
        states[0] = draw(st.sampled_from(("int", "double", "return", "NULL", "while")))
        return "states[0]"
    if kind == "declared twice":
        inputs[0] = state
        return "inputs[0]"
    if kind == "model prefix":
        data.setdefault("parameters", {})[f"{data['name']}_k"] = 1.0
        return f"parameters.{data['name']}_k"
    if kind == "header name":
        # found by the property test: the generated math.h shadowed <math.h> (-I the folder)
        data["name"] = draw(st.sampled_from(("math", "stdlib", "string", "time", "osqp",
                                             "qdldl", "types")))
        return "name"
    if kind == "mass matrix shape":
        data["mass_matrix"] = {"states": [state], "matrix": [[1.0, 0.0], [0.0, 1.0]]}
        return "mass_matrix.matrix"
    if kind == "mass matrix of a non-state":
        data["mass_matrix"] = {"states": ["notastate"], "matrix": [[1.0]]}
        return "mass_matrix.states[0]"
    if kind == "backend":
        data["solver"] = {"backend": "qpoases"}
        return "solver.backend"
    if kind == "initial state length":
        data["simulation"] = {"initial_state": [0.0] * (len(states) + 1)}
        return "simulation.initial_state"
    if kind == "initial state uses a state":
        data["simulation"] = {"initial_state": [state] * len(states)}
        return "simulation.initial_state[0]"
    if kind == "output named as an input":
        data["outputs"][inputs[0]] = "0.5"
        return f"outputs.{inputs[0]}"
    assert kind == "output with a state's name", kind
    data["outputs"][state] = f"2*{state}"
    return f"outputs.{state}"


INVALID_KINDS = (
    "missing key", "unknown key", "missing dynamics", "dynamics of a non-state",
    "undeclared name", "division by zero", "outside the domain", "grammar", "output weights",
    "zero rate weight", "horizon", "sample time", "min > max", "both sides null",
    "expression as a bound", "constraint on an input", "C keyword", "declared twice",
    "model prefix", "header name", "mass matrix shape", "mass matrix of a non-state", "backend",
    "initial state length", "initial state uses a state", "output named as an input",
    "output with a state's name",
)


@st.composite
def invalid_files(draw: st.DrawFn, kind: str) -> tuple[str, str]:
    """A random valid model file made invalid in one known way: ``(key, text)``."""
    model = draw(random_models())
    key = _invalid(model.data, kind, draw)
    return key, model_text(model.data)


@pytest.mark.parametrize("kind", INVALID_KINDS)
def test_invalid_files_are_refused_naming_the_key(
        tmp_path_factory: pytest.TempPathFactory, kind: str) -> None:
    """A known defect is refused by ``check`` (the loader or the symbolic stage) with a
    ModelFileError naming the defective key."""

    @settings(PROPERTY, max_examples=6)
    @given(invalid=invalid_files(kind))
    def run(invalid: tuple[str, str]) -> None:
        refused(tmp_path_factory, kind, invalid)

    run()


def refused(tmp_path_factory: pytest.TempPathFactory, kind: str,
            invalid: tuple[str, str]) -> None:
    key, text = invalid
    note(text)
    path = tmp_path_factory.mktemp("invalid") / "model.yaml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ModelFileError) as caught:
        build_symbolic(load_spec(path))
    assert caught.value.key.startswith(key), (kind, str(caught.value))
