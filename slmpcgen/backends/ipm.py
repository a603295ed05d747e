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
  corrector). Because the LQ problem is solved for the new point (not the step), the dynamics
  hold exactly at every iterate and the equality residual is zero by construction;
* the step length keeps a fraction :data:`TAU` of the distance to the boundary;
* the stopping test: the stationarity residual (inf-norm), the slack residual and the mean
  complementarity ``mu`` all below the tolerance of the precision (:class:`IpmSettings`);
* the iteration bound is fixed (:attr:`IpmSettings.max_iter`), so the worst case is bounded:
  every iteration costs the same (one factorization, two solves). At the bound the iterate is
  used only when it is near a solution (:class:`IpmResult`).

The start is the unconstrained minimizer (``Sigma = 0``), slacks ``max(slack, 1)`` and
multipliers ``1 / t`` (``mu = 1``): the same on every step (an interior-point method gains
little from a warm start, and a cold start makes the worst case the typical case).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.formulations.stages import StageQP

#: Fraction of the distance to the boundary a step keeps (0.995: Mehrotra's usual choice; 1
#: would let a slack reach 0, where Sigma is infinite).
TAU = 0.995
#: Slacks start at least this large (the data of one step is in physical units; 1 is the scale
#: at which the start is far from every boundary yet its mu = 1 is not far from the solution's).
T_START = 1.0
#: The statuses whose iterate a controller applies.
USABLE = frozenset({"solved", "inaccurate"})


@dataclass(frozen=True)
class IpmSettings:
    """The iteration bound and the tolerance of the stopping test.

    ``tol``: the stationarity and slack residuals (inf-norm, in the cost's and the rows' units)
    and ``mu`` below it end the iteration; 1e-8 in double is 8 digits below the unit scale of
    the data and far above rounding (1e-16 times the data's ~1e3 magnitude)."""

    max_iter: int = 30
    tol: float = 1.0e-10


@dataclass(frozen=True)
class IpmResult:
    """The solution (``v``: the increments, ``z``: the stages, ``pi``: the costates), the status
    and the iterations. Statuses: ``solved``; at the iteration bound ``inaccurate`` (residual
    and ``mu`` below the square root of the tolerance: the iterate is used) or ``not_solved``
    (it is not: the controller holds its input, e.g. on an infeasible QP, where ``mu``
    diverges); ``failed``: a Cholesky factorization broke down."""

    v: Array  # (N, nv)
    z: Array  # (N+1, nz)
    pi: Array  # (N+1, nz): pi_i multiplies z_i = A z_{i-1} + ...; pi_0 unused
    lam_lo: Array
    lam_hi: Array
    status: str
    iterations: int
    mu: float
    residual: float


@dataclass(frozen=True)
class Factor:
    """One Riccati factorization: ``P_i`` (stages 1..N), the Cholesky factor of
    ``Re_i = R_i + B_i' P_{i+1} B_i`` and ``Se_i = B_i' P_{i+1} A_i`` (stages 0..N-1)."""

    P: Array
    L: Array
    Se: Array


def factorize(qp: StageQP, Qt: Array) -> Factor | None:
    """The backward Riccati recursion of the LQ problem with stage Hessians ``Qt`` (``None``
    when a Cholesky breaks down: ``Re`` not positive definite)."""
    n, nz, nv = qp.B.shape
    P = np.zeros((n + 1, nz, nz))
    L = np.zeros((n, nv, nv))
    Se = np.zeros((n, nv, nz))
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
        if i > 0:
            # Joseph's form P = Qt + (A + BK)' P (A + BK) + K'RK: a sum of positive
            # semidefinite terms, so rounding cannot make P indefinite (the textbook
            # Qt + A'PA - Se' Re^-1 Se cancels when Sigma is large and loses it).
            gain = -_chol_solve(L[i], Se[i])
            closed = a + b @ gain
            pnew = Qt[i] + closed.T @ P[i + 1] @ closed + gain.T @ qp.R[i] @ gain
            P[i] = 0.5 * (pnew + pnew.T)
    return Factor(P, L, Se)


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
        v[i] = k[i] - _chol_solve(f.L[i], f.Se[i] @ z[i])
        z[i + 1] = qp.A[i] @ z[i] + qp.B[i] @ v[i] + b[i]
        pi[i + 1] = f.P[i + 1] @ z[i + 1] + p[i + 1]
    return v, z, pi


def _chol_solve(lower: Array, rhs: Array) -> Array:
    y = np.linalg.solve(lower, rhs)
    return np.linalg.solve(lower.T, y)


def _step_to_boundary(value: Array, step: Array, mask: Array) -> float:
    """The largest ``a <= 1`` with ``value + a step >= 0`` on the rows of ``mask``."""
    shrinking = mask & (step < 0)
    if not np.any(shrinking):
        return 1.0
    return float(min(1.0, np.min(-value[shrinking] / step[shrinking])))


def solve_stage_qp(qp: StageQP, settings: IpmSettings) -> IpmResult:
    """Solve ``qp`` by the predictor-corrector interior-point method (see the module)."""
    n, nz, nv = qp.B.shape
    D = qp.D[1:]  # (N, m, nz): stage i + 1
    has_lo = np.isfinite(qp.lo[1:])
    has_hi = np.isfinite(qp.hi[1:])
    lo = np.where(has_lo, qp.lo[1:], 0.0)
    hi = np.where(has_hi, qp.hi[1:], 0.0)
    rows = int(has_lo.sum() + has_hi.sum())
    no_b = np.zeros((n, nz))
    no_z0 = np.zeros(nz)
    scale = 1.0 + max(float(np.max(np.abs(qp.q))), float(np.max(np.abs(lo), initial=0.0)),
                      float(np.max(np.abs(hi), initial=0.0)))

    f0 = factorize(qp, qp.Q)
    if f0 is None:
        return _failed(qp)
    v, z, pi = lq_solve(qp, f0, qp.q, np.zeros((n, nv)), qp.b, qp.z0)
    dz = np.einsum("imz,iz->im", D, z[1:])
    t_lo = np.where(has_lo, np.maximum(dz - lo, T_START), 1.0)
    t_hi = np.where(has_hi, np.maximum(hi - dz, T_START), 1.0)
    l_lo = np.where(has_lo, 1.0 / t_lo, 0.0)
    l_hi = np.where(has_hi, 1.0 / t_hi, 0.0)

    def residuals() -> tuple[Array, Array, Array, Array, float]:
        """Stationarity in z (stages 1..N) and v, the slack residuals and mu."""
        dz_ = np.einsum("imz,iz->im", D, z[1:])
        grad_z = (np.einsum("iab,ib->ia", qp.Q[1:], z[1:]) + qp.q[1:] - pi[1:]
                  + np.einsum("imz,im->iz", D, l_hi - l_lo))
        grad_z[:-1] += np.einsum("iba,ib->ia", qp.A[1:], pi[2:])
        grad_v = np.einsum("iab,ib->ia", qp.R, v) + np.einsum("iba,ib->ia", qp.B, pi[1:])
        r_lo_ = np.where(has_lo, dz_ - lo - t_lo, 0.0)
        r_hi_ = np.where(has_hi, hi - dz_ - t_hi, 0.0)
        mu_ = float((l_lo * t_lo).sum() + (l_hi * t_hi).sum()) / max(rows, 1)
        return grad_z, grad_v, r_lo_, r_hi_, mu_

    def converged(gz: Array, gv: Array, rl: Array, rh: Array, mu_: float) -> tuple[bool, float]:
        res = max(float(np.max(np.abs(gz))), float(np.max(np.abs(gv))),
                  float(np.max(np.abs(rl), initial=0.0)), float(np.max(np.abs(rh), initial=0.0)))
        return res <= settings.tol * scale and mu_ <= settings.tol * scale, res

    iterations = 0
    for iterations in range(settings.max_iter + 1):
        grad_z, grad_v, r_lo, r_hi, mu = residuals()
        done, res = converged(grad_z, grad_v, r_lo, r_hi, mu)
        if done:
            return IpmResult(v, z, pi, l_lo, l_hi, "solved", iterations, mu, res)
        if iterations == settings.max_iter or not np.isfinite(res):
            break
        s_lo = np.where(has_lo, l_lo / t_lo, 0.0)
        s_hi = np.where(has_hi, l_hi / t_hi, 0.0)
        Qt = qp.Q.copy()
        Qt[1:] += np.einsum("imz,im,imy->izy", D, s_lo + s_hi, D)
        f = factorize(qp, Qt)
        if f is None:
            return _failed(qp)

        def direction(rc_lo: Array, rc_hi: Array) -> tuple[Array, ...]:
            """The Newton step for complementarity right-hand sides ``rc`` (an LQ problem in
            the step: zero start and no affine term, the dynamics hold at every iterate)."""
            bracket = (np.where(has_hi, rc_hi / t_hi, 0.0) - s_hi * r_hi
                       - np.where(has_lo, rc_lo / t_lo, 0.0) + s_lo * r_lo)
            gz = np.zeros((n + 1, nz))
            gz[1:] = grad_z + np.einsum("imz,im->iz", D, bracket)
            dv, dzs, dpi = lq_solve(qp, f, gz, grad_v, no_b, no_z0)
            ddz = np.einsum("imz,iz->im", D, dzs[1:])
            dt_lo = np.where(has_lo, ddz + r_lo, 0.0)
            dt_hi = np.where(has_hi, -ddz + r_hi, 0.0)
            dl_lo = np.where(has_lo, (rc_lo - l_lo * dt_lo) / t_lo, 0.0)
            dl_hi = np.where(has_hi, (rc_hi - l_hi * dt_hi) / t_hi, 0.0)
            return dv, dzs, dpi, dt_lo, dt_hi, dl_lo, dl_hi

        # predictor (affine scaling): rc = -lam t
        _, _, _, at_lo, at_hi, al_lo, al_hi = direction(-l_lo * t_lo, -l_hi * t_hi)
        alpha = min(_step_to_boundary(t_lo, at_lo, has_lo), _step_to_boundary(t_hi, at_hi, has_hi),
                    _step_to_boundary(l_lo, al_lo, has_lo), _step_to_boundary(l_hi, al_hi, has_hi))
        mu_aff = float(((t_lo + alpha * at_lo) * (l_lo + alpha * al_lo)).sum()
                       + ((t_hi + alpha * at_hi) * (l_hi + alpha * al_hi)).sum()) / max(rows, 1)
        centre = (mu_aff / mu) ** 3 if mu > 0 else 0.0
        # corrector: rc = -lam t + sigma mu - dt_aff dlam_aff
        rc_lo = np.where(has_lo, -l_lo * t_lo + centre * mu - at_lo * al_lo, 0.0)
        rc_hi = np.where(has_hi, -l_hi * t_hi + centre * mu - at_hi * al_hi, 0.0)
        dv, dzs, dpi, dt_lo, dt_hi, dl_lo, dl_hi = direction(rc_lo, rc_hi)
        alpha = min(1.0, TAU * min(
            _step_to_boundary(t_lo, dt_lo, has_lo), _step_to_boundary(t_hi, dt_hi, has_hi),
            _step_to_boundary(l_lo, dl_lo, has_lo), _step_to_boundary(l_hi, dl_hi, has_hi)))
        v = v + alpha * dv
        z = z + alpha * dzs
        pi = pi + alpha * dpi
        t_lo, t_hi = t_lo + alpha * dt_lo, t_hi + alpha * dt_hi
        l_lo, l_hi = l_lo + alpha * dl_lo, l_hi + alpha * dl_hi
    loose = np.sqrt(settings.tol) * scale  # the bound's iterate is used if it is near
    usable = bool(np.isfinite(res) and res <= loose and mu <= loose)
    return IpmResult(v, z, pi, l_lo, l_hi, "inaccurate" if usable else "not_solved",
                     iterations, mu, res)


def _failed(qp: StageQP) -> IpmResult:
    n, nz, nv = qp.B.shape
    m = qp.D.shape[1]
    return IpmResult(np.zeros((n, nv)), np.zeros((n + 1, nz)), np.zeros((n + 1, nz)),
                     np.zeros((n, m)), np.zeros((n, m)), "failed", 0, float("nan"), float("nan"))
