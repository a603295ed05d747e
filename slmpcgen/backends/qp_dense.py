"""Dense dual active-set QP solver (Goldfarb and Idnani 1983): the numpy reference of the C one.

Solves::

    min 1/2 x'Hx + g'x   subject to   lb_i <= a_i'x <= ub_i,  i < m,

with ``H`` symmetric positive definite. A bound with ``|bound| >= 1e30`` is absent; a row with
``lb_i == ub_i`` is an equality. The method is that of

    D. Goldfarb and A. Idnani, "A numerically stable dual method for solving strictly convex
    quadratic programs", Mathematical Programming 27:1-33, 1983,

as implemented in QuadProg (Turlach's ``qpgen2``): start from the unconstrained minimum
``x = -H^-1 g``, the optimum of the problem with no constraint, and add violated constraints one
at a time, each addition a primal-dual step that keeps the iterate optimal for the subproblem of
the active constraints, dropping an active constraint whenever its multiplier would become
negative (a "partial step"). Every row side is turned into ``n'x >= b``: the lower side is
``a'x >= lb`` (``n = a``), the upper side ``-a'x >= -ub`` (``n = -a``).

A warm start (the previous active set of a sequence of similar QPs) is a hot start: its rows are
factorized at once as equalities, which costs only the rotations of the factor updates, and
rows whose multiplier comes out negative are dropped until the point is dual feasible, a valid
start of the method. Adding them one by one by primal-dual steps would cost a full iteration
each (the step direction, the ratio test, the refresh of ``x`` and ``u``) and would try only the
rows violated at the moment they are reached, so that the others come back later through the
main loop.

The factorization is kept as in the paper's Section 4, ``J J' = H^-1`` and an upper
triangular ``R`` with ``J' N = [R; 0]`` for the matrix ``N`` of active normals, both updated with
Givens rotations. ``H = V'V`` is factorized from the last variable to the first, so that
``J = V^-1`` is lower triangular: the C skips the structural zeros of ``J`` that this gives (and
that the rotations keep) in its products and rotations, which only leaves out exact zeros; this
module computes the dense products. Here ``J`` is stored transposed (``Jt``, its rows are the
columns of ``J``), the layout of the C code, so this module can be compared with it step for step:
:func:`slmpcgen.backends.active_set.render_qp_dense` renders the C templates ``qp_dense.h.j2``
and ``qp_dense.c.j2``, which carry out the same operations in the same order, with the same
tolerances and tie-breaks.

Active set encoding (shared with the C): the upper side of row ``i`` is ``i``, the lower side
``-(i + 1)`` (:func:`encode_side`, :func:`decode_side`). An equality row is active on the side
its residual had when it was added (or that its warm-start code names); its multiplier is
free.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
import scipy.linalg

from slmpcgen.arrays import Array

#: Bounds at least this large in magnitude are absent (OSQP's and the C solver's infinity).
QP_INFTY = 1.0e30
#: Unit roundoff of double, the precision of this reference and of the tested C build.
EPS = float(np.finfo(np.float64).eps)
#: "Violated" means ``n'x - b < -FEAS_TOL (|b| + ||a|| ||x||)``. The slack of a row is computed
#: with an error of about ``sqrt(n) eps (|b| + ||a|| ||x||)``, and every primal step leaves the
#: active rows satisfied only up to rounding of that size; 1024 eps (2.3e-13) keeps a row that is
#: exactly at its bound (a duplicate or weakly active row) from being added, dropped and added
#: again, while staying far below any accuracy a caller asks for. Relative to the row's own scale,
#: so rows in metres and rows in rad/s are judged alike.
FEAS_TOL = 1024.0 * EPS
#: A new normal is linearly dependent on the active ones when the part of ``d = J'n`` outside
#: the active columns is this small relative to all of it, ``||d2|| <= DEP_TOL ||d||``
#: (``||d2|| / ||d||`` is the sine of the angle between ``n`` and the span of the active normals
#: in the ``H^-1`` inner product). An exact dependence leaves ``d2`` at rounding level, about
#: ``n eps cond(J) ||d||``, and taking that noise for a direction would make a step of length
#: ``s / ||d2||^2`` along it, so the threshold sits well above: ``sqrt(eps) / 16`` (9.3e-10,
#: about the noise at cond(H) = 1e10). Treating an almost dependent normal as dependent only
#: skips a primal step of relative size ``||d2|| / ||d||``. ``DEP_TOL**2 = eps / 256`` exactly,
#: the constant the C compares with.
DEP_TOL = math.sqrt(EPS) / 16.0
#: Default bound on constraint additions plus drops.
DEFAULT_MAX_ITER = 1000

class QpStatus(IntEnum):
    """Outcome of a solve; the values are the C status codes.

    Non-negative: ``x`` is an iterate of the method. Negative: the input was rejected.
    """

    OK = 0  #: optimal (KKT conditions hold to the tolerances above)
    MAX_ITER = 1  #: the iteration limit was hit; x is the current iterate, possibly infeasible
    INFEASIBLE = 2  #: a violated row cannot be satisfied: the dual step is unbounded
    NOT_CONVEX = -1  #: the Cholesky factorization of H broke down (H not positive definite)
    ERR_SIZE = -2  #: (C only) a size, the warm start or max_iter is out of range


@dataclass(frozen=True)
class DualQpResult:
    """What :func:`solve_qp_dual` returns.

    ``active`` and ``multipliers`` are in the order the rows were added (the order of the columns
    of ``R``); ``y`` is the multiplier vector in OSQP's convention, ``Hx + g + A'y = 0`` with
    ``y_i > 0`` on an active upper bound and ``y_i < 0`` on an active lower bound.
    """

    x: Array
    status: QpStatus
    iterations: int
    active: tuple[int, ...]
    multipliers: Array
    y: Array


@dataclass(frozen=True)
class KktResiduals:
    """Relative violations of the KKT conditions (0 at an exact optimum); see :func:`kkt`."""

    primal: float
    dual_sign: float
    complementarity: float
    stationarity: float


def encode_side(row: int, upper: bool) -> int:
    """Active-set code of one side of a row: ``row`` for the upper side, ``-(row + 1)`` else."""
    return row if upper else -(row + 1)


def decode_side(code: int) -> tuple[int, bool]:
    """``(row, upper)`` of an active-set code (inverse of :func:`encode_side`)."""
    return (code, True) if code >= 0 else (-code - 1, False)


def givens(a: float, b: float) -> tuple[float, float, float]:
    """``(c, s, h)`` with ``[c s; -s c] [a; b] = [h; 0]``, ``h = sqrt(a^2 + b^2)`` without
    overflow (the C code's formula, so both round alike)."""
    big = max(abs(a), abs(b))
    if big == 0.0:
        return 1.0, 0.0, 0.0
    h = big * math.sqrt((a / big) ** 2 + (b / big) ** 2)
    return a / h, b / h, h


def _rotate(x: Array, y: Array, c: float, s: float) -> None:
    """``(x, y) <- (c x + s y, c y - s x)`` in place (two rows of ``Jt`` or of ``R``)."""
    x_old = x.copy()
    x *= c
    x += s * y
    y *= c
    y -= s * x_old


class _DualActiveSet:
    """The state of one solve: the iterate, the factors and the active set."""

    def __init__(self, H: Array, g: Array, A: Array, lb: Array, ub: Array, max_iter: int) -> None:
        self.n, self.m = g.size, A.shape[0]
        self.A, self.lb, self.ub = A, lb, ub
        self.has_lb = np.abs(lb) < QP_INFTY
        self.has_ub = np.abs(ub) < QP_INFTY
        self.equality = self.has_lb & self.has_ub & (lb == ub)
        self.norms = np.sqrt(np.einsum("ij,ij->i", A, A))
        self.max_iter = max_iter
        self.iterations = 0
        # H = V'V with V lower triangular: the Cholesky factorization taken from the last
        # variable to the first (that of H reversed, reversed back), so that J = V^-1 is lower
        # triangular and J' upper triangular (see the C's lo). Raises LinAlgError when H is not
        # positive definite.
        V = np.linalg.cholesky(H[::-1, ::-1]).T[::-1, ::-1]
        # The unconstrained minimum -H^-1 g = -J J'g with J'g = V^-T g (two triangular solves;
        # the C inverts V only when a first row is added).
        self.jtg = scipy.linalg.solve_triangular(V, g, lower=True, trans="T")  # J'g, rotated
        self.x = -scipy.linalg.solve_triangular(V, self.jtg, lower=True)
        self.Jt = scipy.linalg.solve_triangular(V, np.eye(self.n), lower=True).T  # J' = V^-T
        self.R = np.zeros((self.n, self.n))
        self.u = np.zeros(self.n)  # multipliers of the active rows, u >= 0 for inequalities
        self.active: list[int] = []  # codes, in the order of R's columns
        self.side = np.zeros(self.m, dtype=np.int8)  # +1 upper active, -1 lower active

    # ------------------------------------------------------------------ helpers

    def normal(self, code: int) -> tuple[Array, float]:
        """``(n, b)`` of a row side written as ``n'x >= b``."""
        row, upper = decode_side(code)
        if upper:
            return -self.A[row], -float(self.ub[row])
        return self.A[row].copy(), float(self.lb[row])

    # ------------------------------------------------------------------ the method

    def add(self, code: int) -> QpStatus | None:
        """Make the violated side ``code`` active by full and partial steps (paper, Step 2).

        Returns ``None`` once it is added, else the status that ends the solve.
        """
        normal, bound = self.normal(code)
        t_added = 0.0  # the multiplier of the row being added, grown by every step
        while True:
            q = len(self.active)
            d = self.Jt @ normal
            z = self.Jt[q:].T @ d[q:]  # primal direction J2 J2'n
            r = scipy.linalg.solve_triangular(self.R[:q, :q], d[:q])  # dual direction R^-1 d1
            # Partial step: largest t keeping the active inequality multipliers >= 0 (Step 2b).
            drop, t1 = -1, 0.0
            for j in range(q):
                if not self.equality[decode_side(self.active[j])[0]] and r[j] > 0.0:
                    ratio = max(float(self.u[j]), 0.0) / r[j]  # u_j < 0 only by rounding
                    if drop < 0 or ratio < t1:
                        drop, t1 = j, ratio
            d2 = float(d[q:] @ d[q:])
            dependent = d2 <= DEP_TOL**2 * float(d @ d)
            if dependent and drop < 0:
                return QpStatus.INFEASIBLE  # no dual step bounds the multiplier (Step 2c-i)
            if self.iterations >= self.max_iter:
                return QpStatus.MAX_ITER
            slack = float(normal @ self.x) - bound
            # Full step: the row becomes active. The slack is negative in exact arithmetic (a
            # partial step stops short of it); clamping keeps a rounding-level one from
            # stepping backwards.
            t2 = 0.0 if dependent else max(-slack, 0.0) / d2
            partial = dependent or (drop >= 0 and t1 < t2)
            t = t1 if partial else t2
            if not dependent:
                self.x += t * z
            self.u[:q] -= t * r
            t_added += t
            self.iterations += 1
            if partial:
                self.drop(drop)
                continue
            self.append(code, d, t_added)
            self.refresh()
            return None

    def append(self, code: int, d: Array, multiplier: float) -> None:
        """Add a column to the factors (paper, Section 4.1): rotate ``d`` from the bottom so
        that only ``d[:q+1]`` is nonzero, apply the rotations to the columns of ``J``, and append
        ``d[:q+1]`` to ``R``. ``x`` and ``u[:q]`` are left as they are (see :meth:`refresh`)."""
        q = len(self.active)
        for j in range(self.n - 1, q, -1):
            if d[j] != 0.0:
                c, s, h = givens(float(d[j - 1]), float(d[j]))
                d[j - 1], d[j] = h, 0.0
                self.rotate_j(j - 1, c, s)
        self.R[: q + 1, q] = d[: q + 1]
        self.R[q + 1:, q] = 0.0
        self.u[q] = multiplier
        self.active.append(code)
        self.side[decode_side(code)[0]] = 1 if code >= 0 else -1

    def rotate_j(self, j: int, c: float, s: float) -> None:
        """Rotate columns ``j, j+1`` of ``J`` (rows of ``Jt``) and the entries of ``J'g``."""
        _rotate(self.Jt[j], self.Jt[j + 1], c, s)
        a, b = float(self.jtg[j]), float(self.jtg[j + 1])
        self.jtg[j], self.jtg[j + 1] = c * a + s * b, c * b - s * a

    def refresh(self) -> None:
        """Recompute ``x`` and ``u`` from the factors after an addition.

        The steps ``x += t z`` leave the earlier active rows satisfied only up to the rounding
        of ``n_j'z = 0``, which accumulates over the additions (measured: 1e-10 relative after
        30 steps at cond(H) = 1e5). After a full step, ``x`` is the minimum subject to the
        active rows as equalities, which the factors give directly: with ``w = J^-1 x``,
        ``N'x = b`` is ``R'w1 = b`` and ``Hx + g = N u`` is ``w2 = -J2'g``,
        ``R u = w1 + J1'g``; so ``x = J w`` and ``u`` cost two triangular solves and one
        product with ``J``, and errors no longer accumulate from one addition to the next.
        The hot start (:meth:`hot`) computes its point the same way.
        """
        q = len(self.active)
        b = np.array([self.normal(code)[1] for code in self.active])
        R = self.R[:q, :q]
        w1 = scipy.linalg.solve_triangular(R, b, trans="T")
        self.u[:q] = scipy.linalg.solve_triangular(R, w1 + self.jtg[:q])
        self.x = self.Jt.T @ np.concatenate([w1, -self.jtg[q:]])

    def drop(self, k: int) -> None:
        """Remove active position ``k`` (paper, Section 4.2): delete column ``k`` of ``R``,
        restore the upper Hessenberg part with rotations of rows ``j, j+1`` and apply them to
        the same columns of ``J``."""
        q = len(self.active)
        self.side[decode_side(self.active[k])[0]] = 0
        R = np.delete(self.R[:q, :q], k, axis=1)
        for j in range(k, q - 1):
            if R[j + 1, j] != 0.0:
                c, s, h = givens(float(R[j, j]), float(R[j + 1, j]))
                R[j, j], R[j + 1, j] = h, 0.0
                _rotate(R[j, j + 1:], R[j + 1, j + 1:], c, s)
                self.rotate_j(j, c, s)
        self.R[:q, :q] = 0.0
        self.R[: q - 1, : q - 1] = R[: q - 1]
        self.u[k: q - 1] = self.u[k + 1: q].copy()
        self.u[q - 1] = 0.0
        del self.active[k]

    def most_violated(self) -> int | None:
        """The inactive side with the largest normalized violation ``-slack / ||a_i||`` among
        those violated beyond :data:`FEAS_TOL` (a violated zero row, which is infeasible, gets
        ``inf``); ``None`` when none is. One that exceeds the best so far by no more than its
        own tolerance (``tol / ||a_i||``) is a tie, which the lower row (then the lower side)
        wins, so that rounding-level differences (duplicate rows) do not decide. An equality
        row is a candidate on neither side once active."""
        ax = self.A @ self.x
        x_norm = float(np.linalg.norm(self.x))
        free = self.side == 0
        v_sides, tie_sides = [], []
        for has, active_side, slack, bound in (
                (self.has_lb, -1, ax - self.lb, self.lb), (self.has_ub, 1, self.ub - ax, self.ub)):
            eligible = has & np.where(self.equality, free, self.side != active_side)
            with np.errstate(invalid="ignore"):
                tol = FEAS_TOL * (np.abs(bound) + self.norms * x_norm)
                violated = eligible & (slack < -tol)
            safe = np.where(self.norms > 0.0, self.norms, 1.0)
            v_sides.append(np.where(violated, np.where(self.norms > 0.0, -slack / safe, math.inf),
                                    np.nan))
            tie_sides.append(np.where(self.norms > 0.0, tol / safe, 0.0))
        # Candidates in the order row 0 lower, row 0 upper, row 1 lower, ...
        v_all = np.column_stack(v_sides).reshape(-1)
        tie_all = np.column_stack(tie_sides).reshape(-1)
        best: int | None = None
        best_v = 0.0
        for k in np.flatnonzero(~np.isnan(v_all)):
            if best is None or v_all[k] > best_v + tie_all[k]:
                best, best_v = int(k), float(v_all[k])
        return None if best is None else encode_side(best // 2, best % 2 == 1)

    def hot(self, warm: Sequence[int]) -> QpStatus | None:
        """Hot start from the previous active set ``warm`` (tried in order).

        Instead of adding its rows one by one by primal-dual steps, the factors are built for
        all of them at once, as if they were equalities: every code naming a present bound of
        a row not yet active, whose normal is independent of those before it (the test of
        :meth:`add`), is appended by the rotations of :meth:`append` alone. ``x`` and ``u`` are
        then the minimum and the multipliers subject to these rows as equalities
        (:meth:`refresh`): a valid start of the dual method once every inequality multiplier is
        ``>= 0``. While one is negative, the most negative in the units of its row
        (``u_j ||a_j||``) is dropped and ``x``, ``u`` recomputed. Every append and every drop is
        an iteration. Returns ``None`` or the ending status (``MAX_ITER``).
        """
        for code in warm:
            if self.iterations >= self.max_iter:
                break
            row, upper = decode_side(code)
            present = self.equality[row] or (self.has_ub[row] if upper else self.has_lb[row])
            if self.side[row] != 0 or not present:
                continue  # already active (a repeated code), or an absent bound
            normal, _ = self.normal(code)
            q = len(self.active)
            d = self.Jt @ normal
            if float(d[q:] @ d[q:]) <= DEP_TOL**2 * float(d @ d):
                continue  # dependent on the rows before it (or a zero row)
            self.append(code, d, 0.0)
            self.iterations += 1
        if not self.active:
            return None
        while True:
            self.refresh()
            drop, worst = -1, 0.0
            for j, code in enumerate(self.active):
                row = decode_side(code)[0]
                v = float(self.u[j]) * float(self.norms[row])
                if not self.equality[row] and v < worst:
                    drop, worst = j, v
            if drop < 0:
                return None
            if self.iterations >= self.max_iter:
                return QpStatus.MAX_ITER
            self.drop(drop)
            self.iterations += 1

    def y(self) -> Array:
        """Multipliers in OSQP's sign convention (m entries)."""
        y = np.zeros(self.m)
        for k, code in enumerate(self.active):
            row, upper = decode_side(code)
            y[row] += self.u[k] if upper else -self.u[k]
        return y


def solve_qp_dual(H: Array, g: Array, A: Array, lb: Array, ub: Array,
                  active: Sequence[int] | None = None,
                  max_iter: int = DEFAULT_MAX_ITER) -> DualQpResult:
    """Solve ``min 1/2 x'Hx + g'x  s.t.  lb <= A x <= ub`` by the Goldfarb-Idnani dual method.

    Parameters
    ----------
    H
        Symmetric positive definite ``n x n`` matrix (only its lower triangle is read).
    g
        Linear term, ``n`` entries.
    A
        Constraint matrix, ``m x n`` (``m`` may be 0).
    lb, ub
        Row bounds; ``|bound| >= 1e30`` (or infinite) is absent, ``lb_i == ub_i`` an equality.
    active
        Warm start (:meth:`_DualActiveSet.hot`): codes (:func:`encode_side`), typically the
        previous solve's active set, factorized in order as equalities (codes naming an absent
        bound, an active row or a dependent normal are skipped), then rows with a negative
        multiplier dropped; the method goes on from there.
    max_iter
        Bound on the number of constraint additions plus drops.

    Returns
    -------
    DualQpResult
        The solution or the last iterate, the status and the final active set.

    Raises
    ------
    ValueError
        Inconsistent shapes, a warm-start code naming no row, or a negative ``max_iter``.
    """
    H = np.asarray(H, dtype=np.float64)
    g = np.asarray(g, dtype=np.float64).reshape(-1)
    n = g.size
    A = np.asarray(A, dtype=np.float64).reshape(-1, n)
    lb = np.asarray(lb, dtype=np.float64).reshape(-1)
    ub = np.asarray(ub, dtype=np.float64).reshape(-1)
    m = A.shape[0]
    if n < 1 or H.shape != (n, n) or lb.shape != (m,) or ub.shape != (m,):
        raise ValueError(f"shapes: H {H.shape}, g {g.shape}, A {A.shape}, lb {lb.shape}, "
                         f"ub {ub.shape} are not n x n, n, m x n, m, m with n >= 1")
    warm = [int(c) for c in (active or ())]
    if len(warm) > n or any(not 0 <= decode_side(c)[0] < m for c in warm):
        raise ValueError(f"the warm start {warm} names no row of {m} or has more than {n} rows")
    if max_iter < 0:
        raise ValueError(f"max_iter must be >= 0, not {max_iter}")
    H = np.tril(H) + np.tril(H, -1).T
    try:
        if not np.all(np.isfinite(H)):  # LAPACK may return NaN factors instead of failing
            raise np.linalg.LinAlgError("H is not finite")
        state = _DualActiveSet(H, g, A, lb, ub, max_iter)
    except np.linalg.LinAlgError:
        return DualQpResult(x=np.full(n, np.nan), status=QpStatus.NOT_CONVEX, iterations=0,
                            active=(), multipliers=np.zeros(0), y=np.zeros(m))
    status = _run(state, warm)
    q = len(state.active)
    return DualQpResult(x=state.x.copy(), status=status, iterations=state.iterations,
                        active=tuple(state.active), multipliers=state.u[:q].copy(), y=state.y())


def _run(state: _DualActiveSet, warm: Sequence[int]) -> QpStatus:
    """The hot start from the warm rows, then the most violated row until none is left
    (Step 1)."""
    done = state.hot(warm)
    if done is not None:
        return done
    while True:
        chosen = state.most_violated()
        if chosen is None:
            return QpStatus.OK
        done = state.add(chosen)
        if done is not None:
            return done


def kkt(H: Array, g: Array, A: Array, lb: Array, ub: Array, x: Array, y: Array) -> KktResiduals:
    """Relative KKT residuals of ``(x, y)`` (``y`` in OSQP's convention, ``Hx + g + A'y = 0``).

    Parameters
    ----------
    H, g, A, lb, ub
        The problem, as for :func:`solve_qp_dual`.
    x, y
        A primal point and multipliers.

    Returns
    -------
    KktResiduals
        ``primal``: the largest bound violation of a row, over ``max(1, |bound|, |a|'|x|)``;
        ``dual_sign``: the largest multiplier on a side that cannot be active (``y_i > 0`` with
        no upper bound, ``y_i < 0`` with no lower bound; equalities take either sign), over
        ``max(1, ||y||_inf)``; ``complementarity``: the largest ``|y_i|`` times the distance to
        the bound it acts on, over ``max(1, ||y||_inf)`` and the row scale; ``stationarity``:
        ``||Hx + g + A'y||_inf`` over ``max(1, ||Hx||, ||g||, ||A'y||)`` (infinity norms).
    """
    H, g, A = (np.asarray(v, dtype=np.float64) for v in (H, g, A))
    lb, ub, x, y = (np.asarray(v, dtype=np.float64) for v in (lb, ub, x, y))
    A = A.reshape(-1, g.size)
    ax = A @ x
    has_lb, has_ub = np.abs(lb) < QP_INFTY, np.abs(ub) < QP_INFTY
    lo = np.where(has_lb, lb, 0.0)
    hi = np.where(has_ub, ub, 0.0)
    scale = np.maximum.reduce([np.ones_like(ax), np.abs(lo), np.abs(hi), np.abs(A) @ np.abs(x)])
    below = np.where(has_lb, lo - ax, 0.0)
    above = np.where(has_ub, ax - hi, 0.0)
    primal = float(np.max(np.maximum(np.maximum(below, above), 0.0) / scale, initial=0.0))
    y_scale = max(1.0, float(np.max(np.abs(y), initial=0.0)))
    equality = has_lb & has_ub & (lb == ub)
    wrong = np.where(equality, 0.0, np.where(y > 0, np.where(has_ub, 0.0, y),
                                             np.where(has_lb, 0.0, -y)))
    dual_sign = float(np.max(wrong, initial=0.0)) / y_scale
    gap = np.where(y > 0, np.where(has_ub, np.abs(hi - ax), 0.0),
                   np.where(y < 0, np.where(has_lb, np.abs(ax - lo), 0.0), 0.0))
    complementarity = float(np.max(np.abs(y) * gap / scale, initial=0.0)) / y_scale
    hx, aty = H @ x, A.T @ y
    denominator = max(1.0, *(float(np.max(np.abs(v), initial=0.0)) for v in (hx, g, aty)))
    stationarity = float(np.max(np.abs(hx + g + aty), initial=0.0)) / denominator
    return KktResiduals(primal=primal, dual_sign=dual_sign, complementarity=complementarity,
                        stationarity=stationarity)
