"""The dense dual active-set QP solver: C through cffi against the numpy reference, the KKT
conditions and OSQP, on random QPs and on the condensed QPs of the VSA closed loop."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import osqp
import pytest
import scipy.sparse as sparse
from conftest import EXAMPLES, compilers, defined_symbols, example

from slmpcgen.arrays import Array
from slmpcgen.backends.active_set import qp_dense_context, render_qp_dense
from slmpcgen.backends.qp_dense import (
    QP_INFTY,
    DualQpResult,
    QpStatus,
    decode_side,
    encode_side,
    kkt,
    solve_qp_dual,
)
from slmpcgen.formulations.stages import CondensedQP
from slmpcgen.native.cbuild import DEFAULT_COMPILE_ARGS, LoadedC, load_c
from slmpcgen.tools.bench import closed_loop_qps
from slmpcgen.tools.simulate import load_reference

MAX_N = 60
MAX_M = 160
# C against the numpy transcription: the same steps in the same order, different rounding only
# (summation order of the dot products, LAPACK's Cholesky): relative to max(1, ||x||_inf).
TOL_REFERENCE = 1e-10
# KKT residuals of kkt(), relative (see its docstring).
TOL_KKT = 1e-9
# Against OSQP at eps 1e-10 with polishing, its active set re-solved (osqp_solve): relative to
# max(1, ||x||_inf).
TOL_OSQP = 1e-7
# First input of the VSA QPs, absolute [A].
TOL_FIRST_INPUT = 1e-8


# --------------------------------------------------------------------------- the C build

HELPER_H = """\
#ifndef {P}_DENSE_ROWS_H
#define {P}_DENSE_ROWS_H
#include "{p}_qp_dense.h"
/* Solve with A given as a dense row-major m x n matrix (test operator). */
int {p}_dense_solve(int n, int m, {real} *H, const {real} *g, const {real} *a,
                    const {real} *lb, const {real} *ub, {real} *x, int *active, int *n_active,
                    int max_iter, {p}_qp_work *w, int *iterations);
/* row() and product() calls since the last reset. */
void {p}_dense_counts(int *rows, int *products);
#endif
"""

HELPER_C = """\
#include "{p}_dense_rows.h"

typedef struct {{
    int n;
    int m;
    const {real} *a;
}} {p}_dense;

static int {p}_row_calls;
static int {p}_product_calls;

static void {p}_dense_row(const void *ctx, int i, {real} *a)
{{
    const {p}_dense *d = ctx;
    for (int j = 0; j < d->n; ++j) {{
        a[j] = d->a[i * d->n + j];
    }}
    ++{p}_row_calls;
}}

static void {p}_dense_product(const void *ctx, const {real} *x, {real} *ax)
{{
    const {p}_dense *d = ctx;
    for (int i = 0; i < d->m; ++i) {{
        {real} sum = 0;
        for (int j = 0; j < d->n; ++j) {{
            sum += d->a[i * d->n + j] * x[j];
        }}
        ax[i] = sum;
    }}
    ++{p}_product_calls;
}}

int {p}_dense_solve(int n, int m, {real} *H, const {real} *g, const {real} *a,
                    const {real} *lb, const {real} *ub, {real} *x, int *active, int *n_active,
                    int max_iter, {p}_qp_work *w, int *iterations)
{{
    const {p}_dense dense = {{.n = n, .m = m, .a = a}};
    const {p}_qp_rows rows = {{.row = {p}_dense_row, .product = {p}_dense_product,
                               .ctx = &dense}};
    {p}_row_calls = 0;
    {p}_product_calls = 0;
    return {p}_qp_solve(n, m, H, g, &rows, lb, ub, x, active, n_active, max_iter, w,
                        iterations);
}}

void {p}_dense_counts(int *rows, int *products)
{{
    *rows = {p}_row_calls;
    *products = {p}_product_calls;
}}
"""

CDEF = """
#define {P}_QP_OK 0
#define {P}_QP_MAX_ITER 1
#define {P}_QP_INFEASIBLE 2
#define {P}_QP_NOT_CONVEX -1
#define {P}_QP_ERR_SIZE -2
#define {P}_QP_MAX_N ...
#define {P}_QP_MAX_M ...
#define {P}_QP_WORK_BYTES ...
typedef struct {{ ...; }} {p}_qp_work;
int {p}_dense_solve(int n, int m, {real} *H, const {real} *g, const {real} *a,
                    const {real} *lb, const {real} *ub, {real} *x, int *active, int *n_active,
                    int max_iter, {p}_qp_work *w, int *iterations);
void {p}_dense_counts(int *rows, int *products);
void {p}_qp_multipliers(const {p}_qp_work *w, int m, {real} *y);
"""


def write_sources(folder: Path, prefix: str, real: Literal["double", "float"]) -> Path:
    """The rendered solver and the test operator in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in render_qp_dense(prefix, real, MAX_N, MAX_M).items():
        (folder / name).write_text(text)
    fill = {"p": prefix, "P": prefix.upper(), "real": real}
    (folder / f"{prefix}_dense_rows.h").write_text(HELPER_H.format(**fill))
    (folder / f"{prefix}_dense_rows.c").write_text(HELPER_C.format(**fill))
    return folder


@dataclass(frozen=True)
class CResult:
    """One C solve, with the multipliers and the operator calls it made."""

    x: Array
    status: int
    iterations: int
    active: tuple[int, ...]
    y: Array
    row_calls: int
    product_calls: int


@dataclass(frozen=True)
class CSolver:
    """The compiled solver behind a numpy-facing call."""

    c: LoadedC
    prefix: str
    dtype: type[np.floating[Any]]

    @property
    def lib(self) -> Any:
        return self.c.lib

    def solve(self, H: Array, g: Array, A: Array, lb: Array, ub: Array,
              active: Sequence[int] = (), max_iter: int = 1000, n: int | None = None,
              m: int | None = None, n_active: int | None = None) -> CResult:
        ffi, lib, real = self.c.ffi, self.c.lib, self.ctype
        n_var = g.size if n is None else n
        rows = A.shape[0] if m is None else m
        h, a, g_c, lb_c, ub_c = (np.array(v, dtype=self.dtype, order="C")
                                 for v in (H, A, g, lb, ub))
        x = np.full(max(g.size, 1), np.nan, dtype=self.dtype)
        act = np.zeros(max(MAX_N, len(active)), dtype=np.intc)
        act[: len(active)] = active
        count = ffi.new("int *", len(active) if n_active is None else n_active)
        iterations = ffi.new("int *", -1)
        work = ffi.new(f"{self.prefix}_qp_work *")  # zeroed; the solver needs no initialization

        def buf(v: np.ndarray[Any, Any]) -> Any:
            return ffi.from_buffer(f"{real}[]", v)

        solve = getattr(lib, f"{self.prefix}_dense_solve")
        status = solve(n_var, rows, buf(h), buf(g_c), buf(a), buf(lb_c), buf(ub_c), buf(x),
                       ffi.from_buffer("int[]", act), count, max_iter, work, iterations)
        y = np.zeros(max(rows, 1), dtype=self.dtype)
        getattr(lib, f"{self.prefix}_qp_multipliers")(work, rows, buf(y))
        calls = ffi.new("int[2]")
        getattr(lib, f"{self.prefix}_dense_counts")(calls, calls + 1)
        return CResult(x=x[: g.size].astype(np.float64), status=int(status),
                       iterations=int(iterations[0]), active=tuple(int(v) for v in act[:count[0]]),
                       y=y[: A.shape[0]].astype(np.float64), row_calls=int(calls[0]),
                       product_calls=int(calls[1]))

    @property
    def ctype(self) -> str:
        return "float" if self.dtype == np.float32 else "double"


def build(tmp: pytest.TempPathFactory, prefix: str, real: Literal["double", "float"]) -> CSolver:
    src = write_sources(tmp.mktemp(f"{prefix}_src"), prefix, real)
    cdef = CDEF.format(p=prefix, P=prefix.upper(), real=real)
    c = load_c(cdef, [src / f"{prefix}_qp_dense.c", src / f"{prefix}_dense_rows.c"], [src],
               tmp.mktemp(f"{prefix}_build"), headers=[f"{prefix}_dense_rows.h"])
    return CSolver(c, prefix, np.float32 if real == "float" else np.float64)


@pytest.fixture(scope="module")
def qp(tmp_path_factory: pytest.TempPathFactory) -> CSolver:
    return build(tmp_path_factory, "tqp", "double")


@pytest.fixture(scope="module")
def qp_float(tmp_path_factory: pytest.TempPathFactory) -> CSolver:
    return build(tmp_path_factory, "fqp", "float")


# --------------------------------------------------------------------------- problems


@dataclass(frozen=True)
class Problem:
    """``min 1/2 x'Hx + g'x  s.t.  lb <= A x <= ub``."""

    H: Array
    g: Array
    A: Array
    lb: Array
    ub: Array
    label: str


def random_problem(rng: np.random.Generator, n: int, m: int, label: str,
                   log_cond: tuple[float, float] = (0.0, 6.0), spread: float = 2.0) -> Problem:
    """A strictly convex QP, feasible by construction: a point ``x_f`` satisfies every row.

    ``H`` has condition number 10^log_cond (uniform in the exponent) and norm 10^[-1, 2];
    rows are scaled by 10^[-spread, spread], ``g`` by 10^[0, spread]; each row is one of
    lower-only, upper-only, two-sided, equality (at most n / 2 of them) or absent (bounds at
    +-1e30 or +-inf); about one slack in five is zero (``x_f`` on the bound: weakly active
    rows), and a few rows are copies of others (parallel or, with equal bounds, duplicate
    rows: degenerate active sets).
    """
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    eig = np.logspace(0.0, -rng.uniform(*log_cond), n) * 10.0 ** rng.uniform(-1.0, 2.0)
    H = (q * eig) @ q.T
    H = 0.5 * (H + H.T)
    g = rng.normal(size=n) * 10.0 ** rng.uniform(0.0, spread)
    A = rng.normal(size=(m, n)) * 10.0 ** rng.uniform(-spread, spread, size=(m, 1))
    if m >= 4:
        for _ in range(rng.integers(0, 3)):
            A[rng.integers(0, m)] = A[rng.integers(0, m)]
    x_f = rng.normal(size=n)
    ax = A @ x_f
    slack = np.where(rng.random(size=(2, m)) < 0.2, 0.0,
                     rng.exponential(size=(2, m)) * (np.abs(A) @ np.abs(x_f)) * 0.3)
    lb, ub = ax - slack[0], ax + slack[1]
    kinds = rng.choice(["lower", "upper", "two", "eq", "absent"], size=m,
                       p=[0.3, 0.3, 0.25, 0.05, 0.1])
    eq = np.flatnonzero(kinds == "eq")[: n // 2]
    kinds[kinds == "eq"] = "two"
    kinds[eq] = "eq"
    huge = np.where(rng.random(size=m) < 0.5, np.inf, QP_INFTY)
    lb = np.where(np.isin(kinds, ["upper", "absent"]), -huge, lb)
    ub = np.where(np.isin(kinds, ["lower", "absent"]), huge, ub)
    ub = np.where(kinds == "eq", ax, ub)
    lb = np.where(kinds == "eq", ax, lb)
    return Problem(H, g, A, lb, ub, label)


def infeasible_problem(rng: np.random.Generator, n: int, m: int, label: str,
                       how: int) -> Problem:
    """A random feasible QP plus rows that contradict each other.

    ``how`` 0: ``a1'x >= c1``, ``a2'x >= c2``, ``(a1 + a2)'x <= c1 + c2 - 1``; 1: two parallel
    equalities ``a'x = 1``, ``2 a'x = 3``; 2: one row with ``lb > ub``; 3: a zero row with
    ``lb = 1``.
    """
    base = random_problem(rng, n, m, label)
    a1, a2 = rng.normal(size=n), rng.normal(size=n)
    big = np.full(3, np.inf)
    if how == 0:
        rows = np.array([a1, a2, a1 + a2])
        lb = np.array([1.0, 2.0, -np.inf])
        ub = np.array([np.inf, np.inf, 2.0])
    elif how == 1:
        rows = np.array([a1, 2.0 * a1, a2])
        lb, ub = np.array([1.0, 3.0, -np.inf]), np.array([1.0, 3.0, np.inf])
    elif how == 2:
        rows = np.array([a1, a2, a1 - a2])
        lb, ub = np.array([1.0, -big[1], -big[2]]), np.array([0.5, big[1], big[2]])
    else:
        rows = np.array([np.zeros(n), a1, a2])
        lb, ub = np.array([1.0, -np.inf, -np.inf]), np.array([np.inf, 0.0, np.inf])
    at = rng.integers(0, m + 1)
    return Problem(base.H, base.g, np.insert(base.A, at, rows, axis=0),
                   np.insert(base.lb, at, lb), np.insert(base.ub, at, ub), label)


def random_problems(seed: int, count: int, log_cond: tuple[float, float] = (0.0, 6.0),
                    spread: float = 2.0) -> Iterator[Problem]:
    """``count`` problems of :func:`random_problem`, n in 1..40 and m in 0..120."""
    rng = np.random.default_rng(seed)
    for k in range(count):
        n = int(rng.integers(1, 41))
        m = int(rng.integers(0, 121))
        yield random_problem(rng, n, m, f"seed {seed} #{k} n={n} m={m}", log_cond, spread)


# --------------------------------------------------------------------------- checks


def osqp_solve(p: Problem, eps: float = 1e-10) -> tuple[str, Array]:
    """OSQP at ``eps`` with polishing, then its active set polished once more by a dense KKT
    solve (the unconstrained minimum when there is no row).

    OSQP skips its own polishing when it sees no active row ("Polishing not needed"), and
    then returns the ADMM iterate, whose error is its residual times cond(H): 3e-7 on a VSA QP
    with cond 2e5. The extra solve takes the active set by OSQP's own polishing rule
    (``Ax - l < -y`` lower, ``u - Ax < y`` upper) and solves ``[H A_a'; A_a 0]`` by least
    squares, so the answer stays OSQP's (its active set) with the accuracy of a direct solve.
    """
    n = p.g.size
    if p.A.shape[0] == 0:
        return "solved", np.asarray(np.linalg.solve(p.H, -p.g), dtype=np.float64)
    solver = osqp.OSQP()
    lower, upper = np.maximum(p.lb, -QP_INFTY), np.minimum(p.ub, QP_INFTY)
    solver.setup(sparse.csc_matrix(np.triu(p.H)), p.g, sparse.csc_matrix(p.A), lower, upper,
                 eps_abs=eps, eps_rel=eps, eps_prim_inf=1e-9, eps_dual_inf=1e-9,
                 max_iter=200_000, polishing=True, polish_refine_iter=10, verbose=False)
    result = solver.solve(raise_error=False)
    status = str(result.info.status)
    if status != "solved":
        return status, np.zeros(n)
    x, y = np.asarray(result.x, dtype=np.float64), np.asarray(result.y, dtype=np.float64)
    ax = p.A @ x
    low = (ax - lower < -y) & (lower > -QP_INFTY)
    up = (upper - ax < y) & (upper < QP_INFTY)
    rows = np.flatnonzero(low | up)
    a_act = p.A[rows]
    b_act = np.where(low[rows], lower[rows], upper[rows])
    k = np.block([[p.H, a_act.T], [a_act, np.zeros((rows.size, rows.size))]])
    solution = np.linalg.lstsq(k, np.concatenate([-p.g, b_act]), rcond=None)[0]
    return status, solution[:n]


def scaled_gap(x: Array, ref: Array) -> float:
    return float(np.max(np.abs(x - ref), initial=0.0) / max(1.0, np.max(np.abs(ref), initial=0)))


def assert_kkt(p: Problem, x: Array, y: Array, label: str, tol: float = TOL_KKT) -> None:
    res = kkt(p.H, p.g, p.A, p.lb, p.ub, x, y)
    worst = max(res.primal, res.dual_sign, res.complementarity, res.stationarity)
    assert worst <= tol, f"{label}: {res}"


def assert_same_path(c: CResult, ref: DualQpResult, label: str,
                     tol: float = TOL_REFERENCE) -> None:
    """The C and the reference took the same steps (same count, same active set in the same
    order) to the same point and multipliers."""
    assert c.status == int(ref.status), f"{label}: C {c.status}, numpy {ref.status}"
    assert c.iterations == ref.iterations, f"{label}: {c.iterations} vs {ref.iterations}"
    assert c.active == ref.active, label
    assert scaled_gap(c.x, ref.x) <= tol, f"{label}: {scaled_gap(c.x, ref.x):.2e}"
    assert scaled_gap(c.y, ref.y) <= tol, f"{label}: y {scaled_gap(c.y, ref.y):.2e}"


# --------------------------------------------------------------------------- random QPs


def check_random(qp: CSolver, problems: Iterator[Problem], tol_reference: float,
                 tol_kkt: float, against_osqp: bool) -> None:
    with_active = 0
    for p in problems:
        ref = solve_qp_dual(p.H, p.g, p.A, p.lb, p.ub)
        c = qp.solve(p.H, p.g, p.A, p.lb, p.ub)
        assert c.status == QpStatus.OK, p.label
        assert_same_path(c, ref, p.label, tol_reference)
        assert_kkt(p, c.x, c.y, p.label, tol_kkt)
        if against_osqp:
            status, x_osqp = osqp_solve(p)
            assert status == "solved", f"{p.label}: OSQP {status}"
            gap = scaled_gap(c.x, x_osqp)
            assert gap <= TOL_OSQP, f"{p.label}: {gap:.2e}"
        with_active += len(c.active) > 0
    assert with_active > 100  # most problems have active rows


def test_random_qps_match_the_reference_and_kkt(qp: CSolver) -> None:
    """cond(H) up to 1e6, rows scaled over 1e-2..1e2."""
    check_random(qp, random_problems(seed=1983, count=150), TOL_REFERENCE, TOL_KKT, False)


def test_random_qps_match_osqp(qp: CSolver) -> None:
    """Problems OSQP solves reliably at eps 1e-10: cond(H) up to 1e3, rows over 1e-1..1e1.
    (On the wilder set above OSQP stops at 2e5 iterations on a few, and on others reports
    "solved" with a dual residual of O(1), 1e-4 away from the KKT point that the reference and
    the C both reach: its termination test is relative to ||Px||, large there.)"""
    check_random(qp, random_problems(seed=1953, count=150, log_cond=(0.0, 3.0), spread=1.0),
                 TOL_REFERENCE, TOL_KKT, True)


def test_ill_conditioned_random_qps(qp: CSolver) -> None:
    """cond(H) 1e6..1e8: the same path still; the accuracy degrades with cond(H) (measured
    2e-10 from the reference and 3e-9 KKT residual at most over 150 problems)."""
    check_random(qp, random_problems(seed=1988, count=150, log_cond=(6.0, 8.0)),
                 10 * TOL_REFERENCE, 10 * TOL_KKT, False)


def test_random_qps_warm_started_from_their_solution(qp: CSolver) -> None:
    """Warm-started with its own active set (in order and reversed) a problem ends where it
    started, in one iteration per row: the hot start factorizes them, no multiplier comes out
    negative and no row is violated. The C and the reference agree step for step."""
    for p in random_problems(seed=1961, count=60):
        cold = qp.solve(p.H, p.g, p.A, p.lb, p.ub)
        for warm_set in (cold.active, cold.active[::-1]):
            ref = solve_qp_dual(p.H, p.g, p.A, p.lb, p.ub, active=warm_set)
            warm = qp.solve(p.H, p.g, p.A, p.lb, p.ub, active=warm_set)
            assert_same_path(warm, ref, p.label)
            assert warm.active == warm_set and warm.iterations == len(warm_set), p.label
            assert scaled_gap(warm.x, cold.x) <= TOL_REFERENCE, p.label


def test_rows_that_end_early(qp: CSolver) -> None:
    """Rows zero after a random last entry, as the condensed MPC rows (the row of a step
    involves the inputs up to that step) and with zeros inside: the C skips the columns of J
    that are zero on such a row and starts its rotations at the row's last entry. The same
    path as the reference, which multiplies densely, cold and hot-started from the active set
    of a nearby problem; the KKT conditions."""
    rng = np.random.default_rng(1990)
    for p in random_problems(seed=1990, count=60):
        n, m = p.g.size, p.A.shape[0]
        ends = rng.integers(1, n + 1, size=m)
        A = np.where(np.arange(n) < ends[:, None], p.A, 0.0)
        A = np.where(rng.random(size=A.shape) < 0.2, 0.0, A)
        # Feasible by construction again: the finite bounds around A x_f, equalities at it.
        lb, ub = p.lb.copy(), p.ub.copy()
        ax = A @ rng.normal(size=n)
        for bound, sign in ((lb, -1.0), (ub, 1.0)):
            finite = np.abs(bound) < QP_INFTY
            bound[finite] = ax[finite] + sign * rng.exponential(size=int(finite.sum()))
        equality = p.lb == p.ub
        lb[equality] = ub[equality] = ax[equality]
        q = Problem(p.H, p.g, A, lb, ub, f"{p.label} rows ending early")
        cold = qp.solve(q.H, q.g, q.A, q.lb, q.ub)
        assert cold.status == QpStatus.OK, q.label
        assert_same_path(cold, solve_qp_dual(q.H, q.g, q.A, q.lb, q.ub), q.label)
        assert_kkt(q, cold.x, cold.y, q.label)
        nearby = qp.solve(q.H, q.g * 1.1, q.A, q.lb, q.ub)
        warm = qp.solve(q.H, q.g, q.A, q.lb, q.ub, active=nearby.active)
        assert_same_path(warm, solve_qp_dual(q.H, q.g, q.A, q.lb, q.ub,
                                             active=nearby.active), q.label)
        assert scaled_gap(warm.x, cold.x) <= TOL_REFERENCE, q.label


def random_warm_codes(rng: np.random.Generator, p: Problem) -> list[int]:
    """Up to n random side codes of ``p``: any row and side, so some name an absent bound,
    repeat a row (same or other side) or are far from active at the solution."""
    n, m = p.g.size, p.A.shape[0]
    if m == 0:
        return []
    count = int(rng.integers(0, n + 1))
    return [encode_side(int(rng.integers(0, m)), bool(rng.integers(0, 2))) for _ in range(count)]


def test_hot_start_from_random_active_sets(qp: CSolver) -> None:
    """Hot-started from random active sets, C and the reference take the same steps (the
    appends, the drops of negative multipliers, the main loop) and end at the cold solution."""
    rng = np.random.default_rng(1962)
    for p in random_problems(seed=1962, count=60):
        cold = qp.solve(p.H, p.g, p.A, p.lb, p.ub)
        for trial in range(3):
            warm_set = random_warm_codes(rng, p)
            label = f"{p.label} warm {trial}"
            ref = solve_qp_dual(p.H, p.g, p.A, p.lb, p.ub, active=warm_set)
            warm = qp.solve(p.H, p.g, p.A, p.lb, p.ub, active=warm_set)
            assert warm.status == QpStatus.OK, label
            assert_same_path(warm, ref, label)
            assert_kkt(p, warm.x, warm.y, label)
            assert scaled_gap(warm.x, cold.x) <= TOL_REFERENCE, label


def equality_minimum(p: Problem, codes: Sequence[int]) -> tuple[Array, Array]:
    """``(x, u)``: the minimum subject to the sides ``codes`` as equalities and their
    multipliers (``Hx + g = N u``, ``N'x = b``, n'x >= b form), by one dense KKT solve."""
    n = p.g.size
    normals, bounds = [], []
    for code in codes:
        row, upper = decode_side(code)
        normals.append(-p.A[row] if upper else p.A[row])
        bounds.append(-p.ub[row] if upper else p.lb[row])
    N = np.array(normals).reshape(len(codes), n).T
    k = np.block([[p.H, -N], [N.T, np.zeros((len(codes), len(codes)))]])
    solution = np.linalg.solve(k, np.concatenate([-p.g, bounds]))
    return solution[:n], solution[n:]


def test_hot_start_point_is_the_minimum_on_the_warm_rows(qp: CSolver) -> None:
    """Stopped right after the hot start, x is the minimum subject to the warm rows as
    equalities, the multipliers are those of that KKT system (one dense solve, independent of
    the factors), and a point with a negative multiplier loses the row whose u_j ||a_j|| is the
    most negative. Well-conditioned problems (cond(H) <= 1e3, rows over 1e-1..1e1), rows in
    general position: 1e-9 relative."""
    rng = np.random.default_rng(1983)
    dropped = kept = 0
    for p in random_problems(seed=1984, count=80, log_cond=(0.0, 3.0), spread=1.0):
        n, m = p.g.size, p.A.shape[0]
        sides = [encode_side(i, upper) for i in range(m) for upper in (False, True)
                 if abs((p.ub if upper else p.lb)[i]) < QP_INFTY]
        if not sides:
            continue
        picked = rng.permutation(len(sides))[: int(rng.integers(1, n + 1))]
        codes: list[int] = []
        for j in picked:  # distinct rows, normals in general position
            row = decode_side(sides[j])[0]
            rows = [decode_side(c)[0] for c in codes] + [row]
            if row not in rows[:-1] and np.linalg.matrix_rank(p.A[rows], tol=1e-6) == len(rows):
                codes.append(sides[j])
        if not codes:
            continue
        x, u = equality_minimum(p, codes)
        c = qp.solve(p.H, p.g, p.A, p.lb, p.ub, active=codes, max_iter=len(codes))
        label = f"{p.label}: after the appends"
        assert_same_path(c, solve_qp_dual(p.H, p.g, p.A, p.lb, p.ub, active=codes,
                                          max_iter=len(codes)), label)
        assert c.active == tuple(codes), label
        assert scaled_gap(c.x, x) <= 1e-9, f"{label}: {scaled_gap(c.x, x):.1e}"
        y = np.zeros(m)
        for j, code in enumerate(codes):
            y[decode_side(code)[0]] = u[j] if code >= 0 else -u[j]
        assert scaled_gap(c.y, y) <= 1e-9, f"{label}: y {scaled_gap(c.y, y):.1e}"
        kept += 1
        rows = [decode_side(code)[0] for code in codes]
        negative = [j for j, row in enumerate(rows) if u[j] < 0 and p.lb[row] != p.ub[row]]
        if not negative:
            continue
        # One more iteration: the drop, then x is the minimum on the other rows (and the main
        # loop, if it is reached, stops before its first step).
        norms = np.linalg.norm(p.A[rows], axis=1)
        worst = min(negative, key=lambda j: float(u[j] * norms[j]))
        rest = [code for j, code in enumerate(codes) if j != worst]
        c = qp.solve(p.H, p.g, p.A, p.lb, p.ub, active=codes, max_iter=len(codes) + 1)
        label = f"{p.label}: after one drop"
        assert_same_path(c, solve_qp_dual(p.H, p.g, p.A, p.lb, p.ub, active=codes,
                                          max_iter=len(codes) + 1), label)
        assert c.active == tuple(rest), label
        x_rest = equality_minimum(p, rest)[0] if rest else np.linalg.solve(p.H, -p.g)
        assert scaled_gap(c.x, x_rest) <= 1e-9, f"{label}: {scaled_gap(c.x, x_rest):.1e}"
        dropped += 1
    # both paths are exercised (measured: 70 drops over 79 hot starts)
    assert dropped >= 50 and kept >= 70, (dropped, kept)


def test_infeasible_qps_are_reported_by_both(qp: CSolver) -> None:
    """Both report INFEASIBLE (and OSQP 'primal infeasible'). The paths are not compared: on
    the way to an unbounded dual the multipliers grow to 1e14 and more, and rounding-level
    differences decide which row is dropped, so the two may take different (valid) steps."""
    rng = np.random.default_rng(1033)
    for k in range(40):
        n, m = int(rng.integers(2, 41)), int(rng.integers(0, 100))
        p = infeasible_problem(rng, n, m, f"infeasible #{k} n={n} m={m} how={k % 4}", k % 4)
        ref = solve_qp_dual(p.H, p.g, p.A, p.lb, p.ub)
        c = qp.solve(p.H, p.g, p.A, p.lb, p.ub)
        assert ref.status == QpStatus.INFEASIBLE, f"{p.label}: {ref.status}"
        assert c.status == qp.lib.TQP_QP_INFEASIBLE, f"{p.label}: {c.status}"
        assert np.all(np.isfinite(c.x)), p.label
        if k % 4 != 2:  # OSQP refuses l > u at setup
            status, _ = osqp_solve(p, eps=1e-9)
            assert status == "primal infeasible", f"{p.label}: OSQP {status}"


def test_equalities_and_absent_bounds(qp: CSolver) -> None:
    """Equalities only (a least-norm problem with a closed form), and rows with no bound."""
    rng = np.random.default_rng(5)
    for n in (1, 3, 10, 40):
        k = max(1, n // 2)
        A = rng.normal(size=(k, n))
        b = rng.normal(size=k)
        # min 1/2 ||x||^2 s.t. A x = b: x = A'(A A')^-1 b, y = -(A A')^-1 b.
        x_exact = A.T @ np.linalg.solve(A @ A.T, b)
        absent = np.tile([[-np.inf, np.inf], [-QP_INFTY, QP_INFTY], [-2e30, 3e30]], (2, 1))
        A_all = np.vstack([A, rng.normal(size=(6, n))])
        lb = np.concatenate([b, absent[:, 0]])
        ub = np.concatenate([b, absent[:, 1]])
        p = Problem(np.eye(n), np.zeros(n), A_all, lb, ub, f"equalities n={n}")
        c = qp.solve(p.H, p.g, p.A, p.lb, p.ub)
        assert c.status == 0 and scaled_gap(c.x, x_exact) <= 1e-12, p.label
        assert sorted(decode_side(v)[0] for v in c.active) == list(range(k))
        np.testing.assert_allclose(c.y[:k], -np.linalg.solve(A @ A.T, b), rtol=1e-10)
        # exact: the multipliers are zeroed, then only the active rows are written (qp_dense.c)
        assert np.all(c.y[k:] == 0.0)
        assert_same_path(c, solve_qp_dual(p.H, p.g, p.A, p.lb, p.ub), p.label)
        # Either side code of an equality warm-starts it.
        for side in (True, False):
            warm = [encode_side(i, side) for i in range(k)]
            w = qp.solve(p.H, p.g, p.A, p.lb, p.ub, active=warm)
            assert w.status == 0 and w.iterations == k and scaled_gap(w.x, x_exact) <= 1e-12


def test_no_rows_is_the_unconstrained_minimum(qp: CSolver) -> None:
    rng = np.random.default_rng(6)
    for n in (1, 7, 60):
        p = random_problem(rng, n, 0, f"n={n}")
        c = qp.solve(p.H, p.g, p.A, p.lb, p.ub)
        assert c.status == 0 and c.iterations == 0 and c.active == ()
        exact = np.asarray(np.linalg.solve(p.H, -p.g), dtype=np.float64)
        # Both are backward stable solves: apart by about n eps cond(H).
        assert scaled_gap(c.x, exact) <= 1e-14 * np.linalg.cond(p.H), n


# --------------------------------------------------------------------------- bounded work


def test_max_iter_returns_the_iterate_step_for_step(qp: CSolver) -> None:
    """Every prefix of the path: MAX_ITER after exactly max_iter steps with a finite x equal to
    the reference's iterate, so C and numpy agree step for step, not only at the end."""
    rng = np.random.default_rng(7)
    done = 0
    while done < 4:
        p = random_problem(rng, 30, 100, "max_iter")
        full = qp.solve(p.H, p.g, p.A, p.lb, p.ub)
        if full.iterations < 10:
            continue
        done += 1
        for limit in range(full.iterations):
            c = qp.solve(p.H, p.g, p.A, p.lb, p.ub, max_iter=limit)
            ref = solve_qp_dual(p.H, p.g, p.A, p.lb, p.ub, max_iter=limit)
            assert c.status == qp.lib.TQP_QP_MAX_ITER and c.iterations == limit
            assert np.all(np.isfinite(c.x))
            assert_same_path(c, ref, f"max_iter={limit}")
        last = qp.solve(p.H, p.g, p.A, p.lb, p.ub, max_iter=full.iterations)
        assert last.status == 0 and np.array_equal(last.x, full.x)


def test_operator_calls_are_bounded(qp: CSolver) -> None:
    """At most m + n_active + max_iter + 1 row() and max_iter + 1 product() calls."""
    for p in random_problems(seed=8, count=30):
        m = p.A.shape[0]
        for limit in (0, 1, 3, 1000):
            c = qp.solve(p.H, p.g, p.A, p.lb, p.ub, max_iter=limit)
            assert c.product_calls <= limit + 1, p.label
            assert c.row_calls <= m + limit + 1, p.label
            w = qp.solve(p.H, p.g, p.A, p.lb, p.ub, active=c.active, max_iter=limit)
            assert w.row_calls <= m + len(c.active) + limit + 1, p.label


# --------------------------------------------------------------------------- statuses


def test_statuses_for_bad_input(qp: CSolver) -> None:
    lib = qp.lib
    p = random_problem(np.random.default_rng(9), 5, 8, "bad input")
    args = (p.H, p.g, p.A, p.lb, p.ub)
    assert qp.solve(*args, n=0).status == lib.TQP_QP_ERR_SIZE
    assert qp.solve(*args, n=MAX_N + 1).status == lib.TQP_QP_ERR_SIZE
    assert qp.solve(*args, m=-1).status == lib.TQP_QP_ERR_SIZE
    assert qp.solve(*args, m=MAX_M + 1).status == lib.TQP_QP_ERR_SIZE
    assert qp.solve(*args, max_iter=-1).status == lib.TQP_QP_ERR_SIZE
    assert qp.solve(*args, n_active=-1).status == lib.TQP_QP_ERR_SIZE
    assert qp.solve(*args, active=[0] * 6).status == lib.TQP_QP_ERR_SIZE  # more than n
    for bad in (8, -9, 2**31 - 1, -(2**31)):
        assert qp.solve(*args, active=[bad]).status == lib.TQP_QP_ERR_SIZE, bad
    for bad_warm in ([8], [-9]):
        with pytest.raises(ValueError):
            solve_qp_dual(*args, active=bad_warm)
    with pytest.raises(ValueError):
        solve_qp_dual(*args, max_iter=-1)
    indefinite = p.H - 2.0 * np.linalg.eigvalsh(p.H).max() * np.eye(5)
    for H in (indefinite, np.zeros((5, 5)), np.full((5, 5), np.nan)):
        assert qp.solve(H, *args[1:]).status == lib.TQP_QP_NOT_CONVEX
        assert solve_qp_dual(H, *args[1:]).status == QpStatus.NOT_CONVEX
    # Entries on an absent bound are skipped, not errors.
    one_sided = Problem(np.eye(2), np.zeros(2), np.eye(2), np.array([-np.inf, 1.0]),
                        np.array([np.inf, np.inf]), "one-sided")
    c = qp.solve(one_sided.H, one_sided.g, one_sided.A, one_sided.lb, one_sided.ub,
                 active=[encode_side(0, True), encode_side(1, True)])
    assert c.status == 0 and c.active == (encode_side(1, False),) and np.allclose(c.x, [0, 1])
    assert c.y.tolist() == [0.0, -1.0]


def test_only_the_lower_triangle_of_h_is_read(qp: CSolver) -> None:
    p = random_problem(np.random.default_rng(10), 12, 30, "lower")
    garbage = np.tril(p.H) + np.triu(np.full_like(p.H, 1e300), 1)
    a = qp.solve(p.H, p.g, p.A, p.lb, p.ub)
    b = qp.solve(garbage, p.g, p.A, p.lb, p.ub)
    assert np.array_equal(a.x, b.x) and a.active == b.active
    assert np.array_equal(solve_qp_dual(garbage, p.g, p.A, p.lb, p.ub).x,
                          solve_qp_dual(p.H, p.g, p.A, p.lb, p.ub).x)


def test_float_build_solves_well_conditioned_qps(qp_float: CSolver) -> None:
    rng = np.random.default_rng(11)
    for k in range(20):
        p = random_problem(rng, 10, 30, f"float #{k}")
        H = np.eye(10) * 2.0 + 0.1 * p.H / np.linalg.norm(p.H, 2)
        q = Problem(H, p.g / np.abs(p.g).max(), p.A / np.linalg.norm(p.A, axis=1)[:, None],
                    p.lb / np.linalg.norm(p.A, axis=1), p.ub / np.linalg.norm(p.A, axis=1), "f")
        c = qp_float.solve(q.H, q.g, q.A, q.lb, q.ub)
        ref = solve_qp_dual(q.H, q.g, q.A, q.lb, q.ub)
        assert c.status == 0 and scaled_gap(c.x, ref.x) <= 1e-4, p.label


def test_work_struct_size(qp: CSolver) -> None:
    """sizeof(work) is the stated formula for MAX_N, MAX_M, plus at most padding."""
    ffi, lib = qp.c.ffi, qp.lib
    n, m = lib.TQP_QP_MAX_N, lib.TQP_QP_MAX_M
    formula = (n * (n + 1) // 2 + 6 * n + 2 * m) * 8 + (2 * n + 1) * 4 + m
    assert ffi.sizeof("tqp_qp_work") == lib.TQP_QP_WORK_BYTES
    assert formula <= ffi.sizeof("tqp_qp_work") <= formula + 8
    assert (n, m) == (MAX_N, MAX_M)
    assert qp_dense_context("tqp", "double", 3, 0)["max_m"] == 1  # no zero-length arrays


# --------------------------------------------------------------------------- the VSA QPs


@dataclass(frozen=True)
class VsaQps:
    qps: tuple[CondensedQP, ...]


def record_vsa_qps(steps: int) -> tuple[CondensedQP, ...]:
    """The condensed QPs of the first ``steps`` steps of the reference VSA closed loop."""
    spec, model = example("vsa_reaction_wheel")
    reference = load_reference(EXAMPLES / "vsa_reference_16s.csv", spec,
                               (steps - 1) * spec.mpc.sample_time)
    recorded = closed_loop_qps(spec, model, reference)
    assert len(recorded) == steps
    return recorded


@pytest.fixture(scope="module")
def vsa_qps() -> VsaQps:
    return VsaQps(record_vsa_qps(200))


def test_vsa_qps_cold_and_warm(qp: CSolver, vsa_qps: VsaQps) -> None:
    """Each QP of the loop cold and warm-started from the previous step's active set: the same
    path as the reference, the KKT conditions, and OSQP's solution."""
    cold_iterations, warm_iterations = [], []
    to_reference, to_osqp = 0.0, 0.0
    previous: tuple[int, ...] = ()
    for k, q in enumerate(vsa_qps.qps):
        p = Problem(q.P, q.q, q.A, q.l, q.u, f"VSA step {k}")
        cold = qp.solve(p.H, p.g, p.A, p.lb, p.ub)
        warm = qp.solve(p.H, p.g, p.A, p.lb, p.ub, active=previous)
        ref = solve_qp_dual(p.H, p.g, p.A, p.lb, p.ub)
        assert_same_path(cold, ref, p.label)
        assert_same_path(warm, solve_qp_dual(p.H, p.g, p.A, p.lb, p.ub, active=previous),
                         p.label)
        previous = warm.active
        status, x_osqp = osqp_solve(p)
        assert status == "solved", f"{p.label}: OSQP {status}"
        for c in (cold, warm):
            assert c.status == 0, p.label
            assert_kkt(p, c.x, c.y, p.label)
            to_reference = max(to_reference, float(np.abs(c.x[:3] - ref.x[:3]).max()))
            to_osqp = max(to_osqp, float(np.abs(c.x[:3] - x_osqp[:3]).max()))
            assert np.abs(c.x[:3] - x_osqp[:3]).max() <= TOL_FIRST_INPUT, p.label
            assert scaled_gap(c.x, x_osqp) <= TOL_OSQP, p.label
        cold_iterations.append(cold.iterations)
        warm_iterations.append(warm.iterations)
    cold_it, warm_it = np.array(cold_iterations), np.array(warm_iterations)
    busy = cold_it > 0
    print(f"\nVSA {len(cold_it)} QPs ({busy.sum()} with active rows): iterations cold median "
          f"{np.median(cold_it):.0f} max {cold_it.max()}, warm median {np.median(warm_it):.0f} "
          f"max {warm_it.max()}; with active rows cold median {np.median(cold_it[busy]):.0f}, "
          f"warm median {np.median(warm_it[busy]):.0f}; first input: max difference to the "
          f"reference {to_reference:.1e}, to OSQP {to_osqp:.1e}")
    assert warm_it.sum() < cold_it.sum()


# --------------------------------------------------------------------------- build


@pytest.mark.parametrize("real", ["double", "float"])
@pytest.mark.parametrize("cc", list(compilers()))
def test_generated_c_compiles_strictly(tmp_path: Path, cc: str, real: str) -> None:
    src = tmp_path / "src"
    src.mkdir()
    for name, text in render_qp_dense("tqp", real, MAX_N, MAX_M).items():  # type: ignore[arg-type]
        (src / name).write_text(text)
    (src / "only_header.c").write_text('#include "tqp_qp_dense.h"\nint tqp_dummy;\n')
    for source in ("tqp_qp_dense.c", "only_header.c"):
        done = subprocess.run(
            [cc, "-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror", "-O2", f"-I{src}",
             "-c", str(src / source), "-o", str(tmp_path / "out.o")],
            capture_output=True, text=True, check=False)
        assert done.returncode == 0, done.stderr


def test_every_global_symbol_is_prefixed(tmp_path: Path) -> None:
    for name, text in render_qp_dense("tqp", "double", 4, 4).items():
        (tmp_path / name).write_text(text)
    obj = tmp_path / "qp.o"
    subprocess.run(["cc", *DEFAULT_COMPILE_ARGS, "-c", str(tmp_path / "tqp_qp_dense.c"),
                    "-o", str(obj)], check=True)
    assert defined_symbols(obj) == ["tqp_qp_multipliers", "tqp_qp_prepare", "tqp_qp_solve",
                                    "tqp_qp_solve_factored"]


def test_rendering_is_deterministic_and_typed() -> None:
    assert render_qp_dense("tqp", "double", 60, 160) == render_qp_dense("tqp", "double", 60, 160)
    text = "".join(render_qp_dense("vsa", "float", 8, 20).values())
    assert "tqp" not in text and "VSA_QP_MAX_N 8" in text and "VSA_QP_MAX_M 20" in text
    assert "double *" not in text and "const double" not in text and "const float *g" in text
    with pytest.raises(ValueError):
        render_qp_dense("Bad", "double", 4, 4)
    with pytest.raises(ValueError):
        render_qp_dense("ok", "double", 0, 4)
