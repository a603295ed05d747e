"""A primal-dual interior-point method for the stage-wise QP (:class:`StageQP`), its Newton
systems solved by a Riccati recursion: the numpy twin of the generated ``<p>_ipm.c``, written
operation for operation as the C runs it (so that ``validate`` and the tests can follow the C).

Method (Mehrotra's predictor-corrector, as in Rao, Wright and Rawlings 1998 and HPIPM):

* every constraint row ``lo <= d'z <= hi`` has a slack and a multiplier per finite side,
  ``t_lo = d'z - lo``, ``t_hi = hi - d'z`` (kept ``> 0``), ``lam_lo, lam_hi > 0``; a side at
  +-infinity is masked out (its slack 1, multiplier 0, never updated);
* one iteration eliminates slacks and multipliers from the Newton system, which leaves an
  equality-constrained LQ problem with stage Hessians ``Q_i + D_i' Sigma_i D_i``,
  ``Sigma = lam / t``: one Riccati factorization per iteration (a Cholesky of
  ``R_i + B_i' P_{i+1} B_i``, ``nv x nv``, per stage), used by two solves (predictor and
  corrector). The LQ problem is solved for the step from a zero start with no affine term, so
  the dynamics hold at every iterate (the start solves them);
* an equality row (``lo == hi``: no interior) has no slacks but a free multiplier ``y``, its
  Newton rows regularized by ``delta = EQ_DELTA tol scale``: ``d'dz - delta dy = -(d'z - lo)``.
  Eliminated, that is a row of fixed weight ``1 / delta`` in the stage Hessian (as an
  inequality's ``lam / t``) and ``dy = (d'dz + d'z - lo) / delta``; a fixed point is exact
  (``dy = 0`` needs ``d'z = lo``) and after a full step the row misses by ``delta dy``;
* up to :data:`CORRECTORS` centrality correctors (Gondzio) lengthen a short step (below
  :data:`CORRECT_BELOW`), one more solve each on the same factorization;
* the step length keeps a fraction :data:`TAU` of the distance to the boundary, or
  ``1 - mu / scale`` in the local phase (:func:`fraction_to_boundary`);
* the stopping test: the stationarity residual (inf-norm), the slack residual and the duality
  gap ``rows * mu`` (``mu`` the mean complementarity) all below the tolerance of the precision
  times the QP's scale (:class:`IpmSettings`), so the objective is within that of the optimum;
* the iteration bound is fixed (:attr:`IpmSettings.max_iter`), so the worst case is bounded:
  every iteration costs the same (one factorization, two solves). At the bound the iterate is
  used only when it is near a solution (:class:`IpmResult`).

The cold start is the unconstrained minimizer (``Sigma = 0``, :func:`start_weights`), slacks
``max(slack, floor)`` with ``floor = max(1, its largest row violation)`` and multipliers
``MU_START scale / t``. The warm start (:func:`warm_point`: mode ``slmpc``, after a usable
solve) is the last solution shifted by one stage, its inputs rolled out through the start
factorization's feedback (an open-loop run of them diverges on an unstable plant), its
multipliers kept, at least :data:`WARM_LAMBDA` ``scale``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from slmpcgen.arrays import Array, Mask
from slmpcgen.formulations.stages import StageQP

#: Fraction of the distance to the boundary a step keeps (0.995: Mehrotra's usual choice; 1
#: would let a slack reach 0, where Sigma is infinite).
TAU = 0.995
#: A predictor step longer than this marks the local phase, where the step keeps
#: ``1 - mu / scale`` of the distance to the boundary instead of :data:`TAU` (see
#: :func:`fraction_to_boundary`).
FAST = 0.9
#: A fast step is taken only if every pair's complementarity stays at least ``GAMMA`` times
#: their mean after it (the wide neighbourhood of the central path): without it, fast steps
#: pushed single slacks to 1e-10 of their distance and the next Newton systems lost their
#: accuracy (6 of 40 seeded SEA-arm points failed, none with it).
GAMMA = 1e-3
#: Gondzio's centrality correctors per iteration (J. Gondzio, Multiple centrality corrections in
#: a primal-dual method for linear programming, 1996), each one more solve on the iteration's
#: factorization: while the step is shorter than :data:`CORRECT_BELOW`, the complementarity
#: products of the point a step :data:`CORRECT_BY` longer are moved into ``[CORRECT_LOW,
#: CORRECT_HIGH]`` times the target ``centre * mu`` and the step solved again with that
#: right-hand side; it is kept when it is at least ``CORRECT_GAIN * CORRECT_BY`` longer.
#: Measured on the QPs of the reference closed loops (every second step) and of the 36 steps
#: after the VSA's 20 rad/s impulse with soft actuator speeds (tests/test_sparse_soft.py),
#: iterations mean / max: without, double pendulum 5.15 / 6, cart-pole 6.09 / 13, SEA arm
#: 9.02 / 16, VSA 10.04 / 16, the impulse 39.9 / 65 (the stall of a blocked pair: steps of
#: 0.01-0.1 for 30 iterations, the blocking row moving one stage at a time); with two while
#: the step is below 0.9: 5.15 / 6, 6.07 / 13, 8.95 / 16, 9.90 / 16 and 28.1 / 44, at 0.00,
#: 0.03, 0.08, 0.15 and 1.28 correctors per iteration. Sampled differently (every fourth step,
#: a quarter of the impulse's), on every short step (below 1): 25.3 / 36 on the impulse, but
#: 0.6-1.1 correctors per iteration on the closed loops (the double pendulum's C step 23%
#: slower, for no fewer iterations); only on steps below 0.3: 35.2 / 57 (the correctors keep
#: the iterates centred before a stall, not after); three below 0.9: 28.4 / 39. Four, not two,
#: since the warm start (QPs of the whole closed loops, warm / cold, iterations mean / max):
#: VSA (1601 steps) 7.41 / 31 -> 7.38 / 15 warm (its step 706, a weakly active bound's pair
#: stopping every other predictor at 0.04 for 20 iterations), 9.95 / 17 -> 9.91 / 17 cold;
#: VSA N = 80 (400 steps) 9.16 / 15 -> 9.12 / 15; the impulse's 40 steps 14.66 / 31 -> 14.39 /
#: 29 warm, 27.37 / 46 -> 26.05 / 45 cold; cart-pole, SEA arm and double pendulum the same to
#: 0.01 either way; at 0.03 (VSA), 0.08 (N = 80) and 0.31 (impulse) more solves an iteration.
CORRECTORS = 4
CORRECT_BELOW = 0.9
CORRECT_BY = 0.1
CORRECT_LOW = 0.1
CORRECT_HIGH = 10.0
CORRECT_GAIN = 0.1
#: The iteration bound of the generated C (and its twin): cold-started the method needs 5-16
#: on the examples' closed loops (VSA 8-15, cart-pole 4-12, SEA arm 7-15, the double pendulum
#: at N = 100 5), and up to 44 after the VSA's 20 rad/s impulse with soft actuator speeds
#: (tests/test_sparse_soft.py; 30 failed there and the loop was lost); warm-started (mode
#: slmpc) at most 15 on the closed loops and 31 after the impulse (15.4 on average over the 36
#: steps after it, against 28.1 cold). 50 bounds the worst case at 50 factorizations (an
#: infeasible QP ends there).
MAX_ITER = 50
#: The stationarity residual sums the costates' terms (``-pi_i + A' pi_{i+1}``, ``B' pi_{i+1}``),
#: so its rounding is about ``eps * max |pi|`` (``eps`` the precision's unit roundoff) whatever
#: the QP's scale: the residuals stop at ``max(tol * scale, COSTATE_ROUNDING * eps * max |pi|)``.
#: On the float32 double pendulum's far points (validate's box class) ``max |pi|`` is 50 to
#: 1400 times the scale (the unstable plant's costates over 4 s), and the C's residuals stall
#: at 1.2-4.7 ``eps max |pi|``, above ``1e-5 * scale``: the gap then went on down to 1e-18 and
#: the Newton systems lost their accuracy (residual 1e-4 -> 10, ``err_solver`` at the bound on
#: 4 of validate's 20 points and 30 of 200 over seeds 0-3). With 8, 1 of the 20 still failed
#: so (its residual passed 8 ``eps max |pi|`` as the gap came down); with 64, 1 of the 200 (a
#: breakdown at 19 iterations; the twin in double takes 22 there). In double the term binds
#: only where ``max |pi|`` exceeds 7000 times the scale.
COSTATE_ROUNDING = 64
#: Slacks start at least this large, and at least as large as the unconstrained minimizer's
#: largest row violation (a start far outside makes the first steps short: on the VSA's
#: 35-degree steps, a floor of 1 took up to 29 iterations, the violation as floor 13).
T_START = 1.0
#: The start's multipliers are ``MU_START scale / t`` (its complementarity ``MU_START scale``,
#: ``scale`` the QP's, see :class:`IpmSettings`): measured on 72 feasible QPs (validate's points
#: of the cart-pole, the SEA arm and the VSA, and 34 steps of the VSA closed loop), 10 gave the
#: fewest iterations at the worst QP (15; 1: 27, 3: 24, and an unscaled 10: 45) for one more at
#: the median.
MU_START = 10.0
#: The warm start's multipliers are at least ``WARM_LAMBDA scale`` (its slacks at least
#: :data:`T_START`, the cold start's floor without the violation). Measured on the QPs of the
#: reference closed loops with two correctors (with four, :data:`CORRECTORS`, the means over
#: whole loops moved by at most 0.04 and the VSA loop's warm maximum 31 -> 15), mean / max,
#: cold against warm: VSA (first 100 steps)
#: N = 20 9.72 / 16 against 6.75 / 13, N = 80 14.93 / 20 against 10.84 / 14, cart-pole
#: 6.71 / 13 against 3.58 / 7, SEA arm 8.45 / 10 against 5.46 / 8, double pendulum (N = 100)
#: 5.15 / 6 against 3.01 / 5, every QP solved, the solutions the cold start's to its tolerance
#: (a flat QP's within 1e-3). The rollout matters: the shifted inputs run open loop took the
#: double pendulum 12.7 / 28 iterations. A floor of 0.1 for the slacks saved a few more
#: iterations on the VSA at N = 20 (5.94) but one N = 80 QP failed; 0.1 scale for the
#: multipliers gave 7.82 / 16 there.
WARM_LAMBDA = 1.0e-3
#: A warm start needs the last QP's scale within this factor of this one's (its multipliers and
#: slacks are in the last QP's units): after a step at a wild reference or state (the sanitizer
#: campaign's 1e300 entries, solved) the shifted solution took the whole iteration bound where
#: the cold start needs 4 iterations. On the examples' closed loops the scale changes by at most
#: 1.12x from one step to the next.
WARM_SCALE = 10.0
#: An equality row's Newton rows are regularized by ``delta = EQ_DELTA tol scale`` (see the
#: module). After a full step the row misses by ``delta dy``, which moves the objective by
#: about ``y delta dy``: delta must sit well below the stopping tolerance, but the weight
#: ``1 / delta`` it puts into the stage Hessians costs digits. Measured on the float32 cart-pole
#: with its speed held at 0 (validate's solver stage, the worst box point's objective excess in
#: units of the float method's stopping bound, 10 allowed): 17.7 at delta = tol scale, 4.4 at
#: 0.1, 0.61 at 0.01, 1.7 at 1e-3 and 1.4 at 1e-4 (rounding of the larger weight).
EQ_DELTA = 0.01
#: The statuses whose iterate a controller applies.
USABLE = frozenset({"solved", "inaccurate"})


@dataclass(frozen=True)
class IpmSettings:
    """The iteration bound, the tolerance of the stopping test and the start.

    The iteration ends when the stationarity and slack residuals (inf-norm) and the duality gap
    ``rows * mu`` are all below ``tol * scale``, ``scale = 1 +`` the largest gradient or finite
    bound of the QP (relative: the data are in the model's physical units), the residuals
    below ``costate_tol * max |pi|`` instead where that is larger (their rounding floor,
    :data:`COSTATE_ROUNDING`). 1e-10 in double is six digits above rounding at that scale
    (1e-16 times it, and the Newton systems' condition); the generated C uses the values of
    :data:`slmpcgen.backends.riccati_ipm.TOLERANCE` (1e-5 in float) and
    :data:`~slmpcgen.backends.riccati_ipm.COSTATE_TOLERANCE`."""

    max_iter: int = MAX_ITER
    tol: float = 1.0e-10
    costate_tol: float = COSTATE_ROUNDING * float(np.finfo(np.float64).eps)
    t_start: float = T_START
    mu_start: float = MU_START
    correctors: int = CORRECTORS


@dataclass(frozen=True)
class IpmResult:
    """The solution (``v``: the increments, ``z``: the stages, ``pi``: the costates), the status
    and the iterations. Statuses: ``solved``; at the iteration bound ``inaccurate`` (residual
    and duality gap below the square root of the tolerance, times the scale: the iterate is
    used) or ``not_solved``
    (it is not: the controller holds its input, e.g. on an infeasible QP, where ``mu``
    diverges); ``failed``: a Cholesky factorization broke down (away from a solution; near
    one, by the bound's terms, the iterate is ``inaccurate``)."""

    v: Array  # (N, nv)
    z: Array  # (N+1, nz)
    pi: Array  # (N+1, nz): pi_i multiplies z_i = A z_{i-1} + ...; pi_0 unused
    lam_lo: Array
    lam_hi: Array
    status: str
    iterations: int
    mu: float
    residual: float
    scale: float = float("nan")  # the QP's (qp_scale): a warm start needs a similar one


@dataclass(frozen=True)
class Factor:
    """One Riccati factorization: ``P_i`` (stages 1..N), the Cholesky factor of
    ``Re_i = R_i + B_i' P_{i+1} B_i`` and ``Se_i = B_i' P_{i+1} A_i`` (stages 0..N-1)."""

    P: Array
    L: Array
    Se: Array
    #: The feedback gains ``K_i = -Re_i^-1 Se_i`` (the forward pass applies them)
    K: Array


def factorize(qp: StageQP, Qt: Array) -> Factor | None:
    """The backward Riccati recursion of the LQ problem with stage Hessians ``Qt`` (``None``
    when a Cholesky breaks down: ``Re`` not positive definite)."""
    n, nz, nv = qp.B.shape
    P = np.zeros((n + 1, nz, nz))
    L = np.zeros((n, nv, nv))
    Se = np.zeros((n, nv, nz))
    K = np.zeros((n, nv, nz))
    P[n] = Qt[n]
    for i in range(n - 1, -1, -1):
        a, b = qp.A[i], qp.B[i]
        pb = P[i + 1] @ b
        re = qp.R[i] + b.T @ pb
        try:
            L[i] = np.linalg.cholesky(0.5 * (re + re.T))
        except np.linalg.LinAlgError:
            return None
        Se[i] = pb.T @ a
        K[i] = gain = -_chol_solve(L[i], Se[i])
        if i > 0:
            # Joseph's form P = Qt + (A + BK)' P (A + BK) + K'RK: a sum of positive
            # semidefinite terms, so rounding cannot make P indefinite (the textbook
            # Qt + A'PA - Se' Re^-1 Se cancels when Sigma is large and loses it).
            closed = a + b @ gain
            pnew = Qt[i] + closed.T @ P[i + 1] @ closed + gain.T @ qp.R[i] @ gain
            P[i] = 0.5 * (pnew + pnew.T)
    return Factor(P, L, Se, K)


def lq_solve(qp: StageQP, f: Factor, qt: Array, r: Array, b: Array, z0: Array
             ) -> tuple[Array, Array, Array]:
    """The LQ problem's solution on the factorization ``f`` with gradients ``qt`` (stages
    1..N) and ``r`` (0..N-1), affine terms ``b`` and start ``z0``: the inputs, the states and
    the costates ``pi_i = P_i z_i + p_i``."""
    n, nz, nv = qp.B.shape
    p = np.zeros((n + 1, nz))
    k = np.zeros((n, nv))
    p[n] = qt[n]
    for i in range(n - 1, -1, -1):
        pe = p[i + 1] + f.P[i + 1] @ b[i]
        re = r[i] + qp.B[i].T @ pe
        k[i] = -_chol_solve(f.L[i], re)
        if i > 0:
            p[i] = qt[i] + qp.A[i].T @ pe + f.Se[i].T @ k[i]
    z = np.zeros((n + 1, nz))
    v = np.zeros((n, nv))
    pi = np.zeros((n + 1, nz))
    z[0] = z0
    for i in range(n):
        v[i] = k[i] + f.K[i] @ z[i]
        z[i + 1] = qp.A[i] @ z[i] + qp.B[i] @ v[i] + b[i]
        pi[i + 1] = f.P[i + 1] @ z[i + 1] + p[i + 1]
    return v, z, pi


def start_weights(R: Array) -> Array:
    """``R`` of the start's factorization: a zero diagonal entry counts as 1. Only the slacks'
    input ``e_0`` of a soft constraint has one (the model file's rate weights are positive):
    with a linear penalty alone the unconstrained problem is unbounded in the slack, and the
    start is any point the iterations can begin from (their slacks make it interior)."""
    start = np.array(R, dtype=float)
    for stage in start:
        diagonal = np.diag(stage).copy()
        stage[np.diag_indices_from(stage)] = np.where(diagonal == 0.0, 1.0, diagonal)
    return start


def fraction_to_boundary(alpha_aff: float, mu: float, scale: float, tol: float) -> float:
    """The fraction of the distance to the boundary a step keeps: :data:`TAU`, or
    ``1 - max(mu / scale, tol)`` when that is larger and the predictor step ``alpha_aff``
    exceeded :data:`FAST` (the solve then also checks the wide neighbourhood,
    :meth:`_Method.centred`, and takes a step back when the residuals grew).

    A fixed fraction caps the reduction of the residuals at ``1 / (1 - TAU) = 200`` per
    iteration, so the last iterations converged linearly; a fraction tending to 1 with
    ``mu`` keeps the fast local convergence (S. J. Wright, Primal-Dual Interior-Point Methods,
    1997: the step-length parameter tends to 1). Only once the predictor went nearly all the
    way (``alpha_aff > FAST``): a fraction near 1 earlier made the hardest steps longer. Never
    1 (``tol``): a slack at 0 is an infinite barrier Hessian. Measured on the reference closed
    loops (iterations mean / max, fixed fraction against this one): double pendulum 7.8 / 8
    against 5.2 / 6, cart-pole 8.2 / 14 against 6.7 / 14, SEA arm 8.7 / 11 against 8.4 / 11,
    VSA 10.8 / 19 both."""
    if alpha_aff > FAST:
        return max(TAU, 1.0 - max(mu / scale, tol))
    return TAU


def _chol_solve(lower: Array, rhs: Array) -> Array:
    y = np.linalg.solve(lower, rhs)
    return np.linalg.solve(lower.T, y)


def _step_to_boundary(value: Array, step: Array, mask: Mask) -> float:
    """The largest ``a <= 1`` with ``value + a step >= 0`` on the rows of ``mask``."""
    shrinking = mask & (step < 0)
    if not np.any(shrinking):
        return 1.0
    return float(min(1.0, np.min(-value[shrinking] / step[shrinking])))


@dataclass(frozen=True)
class _Point:
    """A primal-dual point, or a Newton step of one: increments, stages (row 0 = z_0, held:
    zero in a step), costates (row 0 unused), slacks and multipliers."""

    v: Array
    z: Array  # (N+1, nz)
    pi: Array  # (N+1, nz)
    t_lo: Array
    t_hi: Array
    l_lo: Array
    l_hi: Array
    y: Array  # the equality rows' multipliers (0 on the other rows)

    def arrays(self) -> tuple[Array, ...]:
        """Its arrays in field order (``dataclasses.astuple`` would copy them)."""
        return (self.v, self.z, self.pi, self.t_lo, self.t_hi, self.l_lo, self.l_hi, self.y)

    def moved(self, step: _Point, alpha: float) -> _Point:
        """``self + alpha step``."""
        return _Point(*(a + alpha * b for a, b in zip(self.arrays(), step.arrays())))


def qp_scale(qp: StageQP) -> float:
    """The scale of the stopping test and the start: ``1 +`` the largest gradient or finite
    bound of the QP."""
    finite = [np.abs(b[np.isfinite(b)]) for b in (qp.lo[1:], qp.hi[1:])]
    return 1.0 + max(float(np.max(np.abs(qp.q))), *(float(f.max(initial=0.0)) for f in finite))


@dataclass(frozen=True)
class _Residuals:
    """Stationarity in z (stages 1..N) and v, the slack residuals and mu at an iterate."""

    grad_z: Array
    grad_v: Array
    r_lo: Array
    r_hi: Array
    r_eq: Array  # d'z - lo on the equality rows (0 on the others)
    mu: float
    costate: float  # max |pi| of stages 1..N: the stationarity's rounding scales with it

    def bound(self, tol: float, costate_tol: float) -> float:
        """The residuals' stopping bound: ``tol`` (already times the scale), or their rounding
        floor ``costate_tol * max |pi|`` where that is larger (:data:`COSTATE_ROUNDING`)."""
        return max(tol, costate_tol * self.costate)

    def norm(self) -> float:
        return max(float(np.max(np.abs(self.grad_z))), float(np.max(np.abs(self.grad_v))),
                   float(np.max(np.abs(self.r_lo), initial=0.0)),
                   float(np.max(np.abs(self.r_hi), initial=0.0)),
                   float(np.max(np.abs(self.r_eq), initial=0.0)))


class _Method:
    """The QP's rows and masks, and the operations of one iteration on them."""

    def __init__(self, qp: StageQP, tol: float) -> None:
        self.qp = qp
        self.n, self.nz, self.nv = qp.B.shape
        self.D = qp.D[1:]  # (N, m, nz): stage i + 1
        self.eq: Mask = np.isfinite(qp.lo[1:]) & (qp.lo[1:] == qp.hi[1:])
        self.has_lo: Mask = np.isfinite(qp.lo[1:]) & ~self.eq
        self.has_hi: Mask = np.isfinite(qp.hi[1:]) & ~self.eq
        self.lo = np.where(self.has_lo | self.eq, qp.lo[1:], 0.0)
        self.hi = np.where(self.has_hi, qp.hi[1:], 0.0)
        self.rows = int(self.has_lo.sum() + self.has_hi.sum())
        self.scale = qp_scale(qp)
        #: The equality rows' weight 1 / delta, delta = EQ_DELTA * tol * scale
        self.eq_weight = 1.0 / (EQ_DELTA * tol * self.scale)

    def values(self, z: Array) -> Array:
        """``D_i z_i`` of stages 1..N."""
        values: Array = np.einsum("imz,iz->im", self.D, z[1:])
        return values

    def residuals(self, it: _Point) -> _Residuals:
        qp, D = self.qp, self.D
        dz = self.values(it.z)
        grad_z = (np.einsum("iab,ib->ia", qp.Q[1:], it.z[1:]) + qp.q[1:] - it.pi[1:]
                  + np.einsum("imz,im->iz", D, it.l_hi - it.l_lo + it.y))
        grad_z[:-1] += np.einsum("iba,ib->ia", qp.A[1:], it.pi[2:])
        grad_v = np.einsum("iab,ib->ia", qp.R, it.v) + np.einsum("iba,ib->ia", qp.B, it.pi[1:])
        r_lo = np.where(self.has_lo, dz - self.lo - it.t_lo, 0.0)
        r_hi = np.where(self.has_hi, self.hi - dz - it.t_hi, 0.0)
        r_eq = np.where(self.eq, dz - self.lo, 0.0)
        mu = float((it.l_lo * it.t_lo).sum() + (it.l_hi * it.t_hi).sum()) / max(self.rows, 1)
        return _Residuals(grad_z, grad_v, r_lo, r_hi, r_eq, mu,
                          float(np.max(np.abs(it.pi[1:]), initial=0.0)))

    def direction(self, it: _Point, res: _Residuals, f: Factor, rc_lo: Array, rc_hi: Array
                  ) -> _Point:
        """The Newton step for complementarity right-hand sides ``rc`` (an LQ problem in the
        step: zero start and no affine term, the dynamics hold at every iterate)."""
        has_lo, has_hi = self.has_lo, self.has_hi
        s_lo = np.where(has_lo, it.l_lo / it.t_lo, 0.0)
        s_hi = np.where(has_hi, it.l_hi / it.t_hi, 0.0)
        bracket = (np.where(has_hi, rc_hi / it.t_hi, 0.0) - s_hi * res.r_hi
                   - np.where(has_lo, rc_lo / it.t_lo, 0.0) + s_lo * res.r_lo
                   + self.eq_weight * res.r_eq)
        gz = np.zeros((self.n + 1, self.nz))
        gz[1:] = res.grad_z + np.einsum("imz,im->iz", self.D, bracket)
        dv, dz, dpi = lq_solve(self.qp, f, gz, res.grad_v, np.zeros((self.n, self.nz)),
                               np.zeros(self.nz))
        ddz = self.values(dz)
        dt_lo = np.where(has_lo, ddz + res.r_lo, 0.0)
        dt_hi = np.where(has_hi, -ddz + res.r_hi, 0.0)
        dl_lo = np.where(has_lo, (rc_lo - it.l_lo * dt_lo) / it.t_lo, 0.0)
        dl_hi = np.where(has_hi, (rc_hi - it.l_hi * dt_hi) / it.t_hi, 0.0)
        dy = np.where(self.eq, self.eq_weight * (ddz + res.r_eq), 0.0)
        return _Point(dv, dz, dpi, dt_lo, dt_hi, dl_lo, dl_hi, dy)

    def centred(self, it: _Point, gamma: float) -> bool:
        """Every pair's complementarity at least ``gamma`` times their mean (the wide
        neighbourhood of the central path)."""
        lo = it.l_lo * it.t_lo
        hi = it.l_hi * it.t_hi
        mu = float(lo.sum() + hi.sum()) / max(self.rows, 1)
        least = min(float(np.min(lo[self.has_lo], initial=np.inf)),
                    float(np.min(hi[self.has_hi], initial=np.inf)))
        return least >= gamma * mu

    def corrected(self, it: _Point, res: _Residuals, f: Factor, step: _Point, boundary: float,
                  rc: tuple[Array, Array], target: float, count: int) -> tuple[_Point, float]:
        """The step after up to ``count`` centrality correctors (:data:`CORRECTORS`) on the
        factorization ``f``, and its distance to the boundary; ``rc`` the corrector's
        complementarity right-hand sides, ``target`` its centre ``centre * mu``."""
        rc_lo, rc_hi = rc
        low, high = CORRECT_LOW * target, CORRECT_HIGH * target
        for _ in range(count):
            alpha = min(1.0, TAU * boundary)
            if alpha >= CORRECT_BELOW:
                break
            trial = it.moved(step, min(1.0, alpha + CORRECT_BY))
            shift = []
            for t, lam, has in ((trial.t_lo, trial.l_lo, self.has_lo),
                                (trial.t_hi, trial.l_hi, self.has_hi)):
                product = t * lam
                shift.append(np.where(has, np.maximum(np.clip(product, low, high) - product,
                                                      -high), 0.0))
            candidate = self.direction(it, res, f, rc_lo + shift[0], rc_hi + shift[1])
            reach = self.step_length(it, candidate)
            if min(1.0, TAU * reach) < alpha + CORRECT_GAIN * CORRECT_BY:
                break
            step, boundary = candidate, reach
            rc_lo, rc_hi = rc_lo + shift[0], rc_hi + shift[1]
        return step, boundary

    def step_length(self, it: _Point, step: _Point) -> float:
        return min(_step_to_boundary(it.t_lo, step.t_lo, self.has_lo),
                   _step_to_boundary(it.t_hi, step.t_hi, self.has_hi),
                   _step_to_boundary(it.l_lo, step.l_lo, self.has_lo),
                   _step_to_boundary(it.l_hi, step.l_hi, self.has_hi))


def warm_point(qp: StageQP, method: _Method, f0: Factor, last: IpmResult, t_start: float
               ) -> _Point:
    """The warm start from the last step's solution ``last``, as the C forms it: its stages
    shifted by one stage (the last repeated), ``zs_i = last.z[i + 1]``, and its increments,
    ``vs_i = last.v[i + 1]`` (the last stage's 0), rolled out from ``z_0`` through the start
    factorization's gains, ``v_i = vs_i + K_i (z_i - zs_i)``: the dynamics hold, and on an
    unstable plant the run stays near ``zs`` (an open-loop run of ``vs`` diverges). Costates
    and multipliers shifted, the multipliers at least :data:`WARM_LAMBDA` ``scale``; slacks
    ``max(slack, t_start)``; the equality rows' multipliers 0, as cold."""
    n, nz, nv = qp.B.shape
    vs = np.vstack([last.v[1:], np.zeros((1, nv))])
    zs = np.vstack([last.z[1:], last.z[-1:]])
    v = np.zeros((n, nv))
    z = np.zeros((n + 1, nz))
    z[0] = qp.z0
    for i in range(n):
        v[i] = vs[i] + f0.K[i] @ (z[i] - zs[i])
        z[i + 1] = qp.A[i] @ z[i] + qp.B[i] @ v[i] + qp.b[i]
    pi = np.vstack([last.pi[:1], last.pi[2:], last.pi[-1:]])
    dz = method.values(z)
    has_lo, has_hi = method.has_lo, method.has_hi
    least = WARM_LAMBDA * method.scale
    t_lo = np.where(has_lo, np.maximum(dz - method.lo, t_start), 1.0)
    t_hi = np.where(has_hi, np.maximum(method.hi - dz, t_start), 1.0)
    l_lo = np.where(has_lo, np.maximum(np.vstack([last.lam_lo[1:], last.lam_lo[-1:]]), least),
                    0.0)
    l_hi = np.where(has_hi, np.maximum(np.vstack([last.lam_hi[1:], last.lam_hi[-1:]]), least),
                    0.0)
    return _Point(v, z, pi, t_lo, t_hi, l_lo, l_hi, np.zeros_like(t_lo))


def cold_point(qp: StageQP, method: _Method, f0: Factor, settings: IpmSettings) -> _Point:
    """The cold start: the unconstrained minimizer (the LQ solution on ``f0``), slacks
    ``max(slack, floor)``, ``floor = max(t_start, the largest row violation)``, multipliers
    ``mu_start scale / t``."""
    n, _, nv = qp.B.shape
    has_lo, has_hi = method.has_lo, method.has_hi
    v, z, pi = lq_solve(qp, f0, qp.q, np.zeros((n, nv)), qp.b, qp.z0)
    dz = method.values(z)
    violation = max(float(np.max(np.where(has_lo, method.lo - dz, 0.0), initial=0.0)),
                    float(np.max(np.where(has_hi, dz - method.hi, 0.0), initial=0.0)))
    floor = max(settings.t_start, violation)
    t_lo = np.where(has_lo, np.maximum(dz - method.lo, floor), 1.0)
    t_hi = np.where(has_hi, np.maximum(method.hi - dz, floor), 1.0)
    mu0 = settings.mu_start * method.scale
    return _Point(v, z, pi, t_lo, t_hi, np.where(has_lo, mu0 / t_lo, 0.0),
                  np.where(has_hi, mu0 / t_hi, 0.0), np.zeros_like(t_lo))


def solve_stage_qp(qp: StageQP, settings: IpmSettings,
                   trace: list[tuple[float, float, float, float]] | None = None,
                   warm_from: IpmResult | None = None) -> IpmResult:
    """Solve ``qp`` by the predictor-corrector interior-point method (see the module);
    ``trace`` receives ``(residual, mu, predictor step, step)`` of every iteration. ``warm_from``:
    the previous step's result, the warm start (:func:`warm_point`) when its status is usable
    (``None``, unusable, or of a scale more than :data:`WARM_SCALE` away: the cold start). A
    warm start that ends unusable before the
    iteration bound is followed by the cold one with the iterations left (the bound stays the
    solve's)."""
    method = _Method(qp, settings.tol)
    f0 = factorize(replace(qp, R=start_weights(qp.R)), qp.Q)
    if f0 is None:
        return _failed(qp)
    if warm_from is None or warm_from.status not in USABLE or not (
            warm_from.scale <= WARM_SCALE * method.scale
            and method.scale <= WARM_SCALE * warm_from.scale):
        return _iterate(qp, method, settings, cold_point(qp, method, f0, settings),
                        settings.max_iter, trace)
    warm = _iterate(qp, method, settings, warm_point(qp, method, f0, warm_from, settings.t_start),
                    settings.max_iter, trace)
    if warm.status in USABLE or warm.iterations >= settings.max_iter:
        return warm
    cold = _iterate(qp, method, settings, cold_point(qp, method, f0, settings),
                    settings.max_iter - warm.iterations, trace)
    return replace(cold, iterations=warm.iterations + cold.iterations)


def _iterate(qp: StageQP, method: _Method, settings: IpmSettings, it: _Point, budget: int,
             trace: list[tuple[float, float, float, float]] | None) -> IpmResult:
    """The iterations from the start ``it``, at most ``budget`` of them."""
    has_lo, has_hi = method.has_lo, method.has_hi
    tol = settings.tol * method.scale
    iterations, res, norm = 0, method.residuals(it), float("nan")
    bound = res.bound(tol, settings.costate_tol)
    fast = True  # the adaptive fraction is allowed (until a back-off, see below)
    last: tuple[_Point, float, float] | None = None  # a fast step: (step, alpha, TAU's alpha)
    for iterations in range(budget + 1):
        previous = norm
        res = method.residuals(it)
        norm = res.norm()
        bound = res.bound(tol, settings.costate_tol)
        if last is not None and norm > previous and norm > bound:
            # The residuals are linear in the step: (1 - alpha) times the last ones in exact
            # arithmetic. Grown, they are rounding of a step too near the boundary: take
            # TAU's step along the same direction instead, and TAU from here on.
            step, taken, safe = last
            it = it.moved(step, safe - taken)
            res = method.residuals(it)
            norm = res.norm()
            bound = res.bound(tol, settings.costate_tol)
            fast = False
        last = None
        if norm <= bound and res.mu * method.rows <= tol:  # the duality gap rows * mu
            return IpmResult(it.v, it.z, it.pi, it.l_lo, it.l_hi, "solved", iterations, res.mu,
                             norm, method.scale)
        if iterations == budget or not np.isfinite(norm):
            break
        Qt = qp.Q.copy()
        sigma = (np.where(has_lo, it.l_lo / it.t_lo, 0.0)
                 + np.where(has_hi, it.l_hi / it.t_hi, 0.0)
                 + np.where(method.eq, method.eq_weight, 0.0))
        Qt[1:] += np.einsum("imz,im,imy->izy", method.D, sigma, method.D)
        f = factorize(qp, Qt)
        if f is None:  # a breakdown near the solution: its iterate, on the bound's terms
            loose = np.sqrt(settings.tol) * method.scale
            if norm <= max(loose, bound) and res.mu * method.rows <= loose:
                return IpmResult(it.v, it.z, it.pi, it.l_lo, it.l_hi, "inaccurate", iterations,
                                 res.mu, norm, method.scale)
            return _failed(qp, iterations)
        # predictor (affine scaling): rc = -lam t
        aff = method.direction(it, res, f, -it.l_lo * it.t_lo, -it.l_hi * it.t_hi)
        alpha_aff = method.step_length(it, aff)
        mu_aff = float(((it.t_lo + alpha_aff * aff.t_lo) * (it.l_lo + alpha_aff * aff.l_lo)).sum()
                       + ((it.t_hi + alpha_aff * aff.t_hi) * (it.l_hi + alpha_aff * aff.l_hi)).sum()
                       ) / max(method.rows, 1)
        centre = (mu_aff / res.mu) ** 3 if res.mu > 0 else 0.0
        # corrector: rc = -lam t + centre mu - dt_aff dlam_aff
        rc_lo = np.where(has_lo, -it.l_lo * it.t_lo + centre * res.mu - aff.t_lo * aff.l_lo, 0.0)
        rc_hi = np.where(has_hi, -it.l_hi * it.t_hi + centre * res.mu - aff.t_hi * aff.l_hi, 0.0)
        step = method.direction(it, res, f, rc_lo, rc_hi)
        step, boundary = method.corrected(it, res, f, step, method.step_length(it, step),
                                          (rc_lo, rc_hi), centre * res.mu, settings.correctors)
        tau = fraction_to_boundary(alpha_aff, res.mu, method.scale, settings.tol) if fast \
            else TAU
        alpha = min(1.0, tau * boundary)
        if tau > TAU and not method.centred(it.moved(step, alpha), GAMMA):
            alpha = min(1.0, TAU * boundary)
            tau = TAU
        if trace is not None:
            trace.append((norm, res.mu, alpha_aff, alpha))
        if tau > TAU:
            last = (step, alpha, min(1.0, TAU * boundary))
        it = it.moved(step, alpha)
    loose = np.sqrt(settings.tol) * method.scale  # the bound's iterate is used if it is near
    usable = bool(np.isfinite(norm) and norm <= max(loose, bound)
                  and res.mu * method.rows <= loose)
    return IpmResult(it.v, it.z, it.pi, it.l_lo, it.l_hi,
                     "inaccurate" if usable else "not_solved", iterations, res.mu, norm,
                     method.scale)


def _failed(qp: StageQP, iterations: int = 0) -> IpmResult:
    n, nz, nv = qp.B.shape
    m = qp.D.shape[1]
    return IpmResult(np.zeros((n, nv)), np.zeros((n + 1, nz)), np.zeros((n + 1, nz)),
                     np.zeros((n, m)), np.zeros((n, m)), "failed", iterations, float("nan"),
                     float("nan"))
