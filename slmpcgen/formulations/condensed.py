"""The numpy/scipy reference SLMPC: the oracle every generated-C stage is compared against.

One control step, as in the paper (Section II) with the errata applied:

1. :func:`linearize` at ``x_op = x_k`` (measured) and ``u_op = u_{k-1}`` (applied last):
   ``d/dt x ~ A_c x + B_c u + K_c`` with ``K_c = F(x_op, u_op) - A_c x_op - B_c u_op``, and the
   same affine form for the outputs and the constraint functions;
2. :func:`discretize` exactly with the augmented exponential
   ``expm([[A_c, B_c, K_c], [0, 0, 0]] T_s) = [[A_d, B_d, K_d], [0, I, 0]]`` (errata 3: works for
   singular ``A_c``);
3. :func:`predict` states, outputs and constraint functions at ``k+1..k+N`` as affine functions of
   the input increments (errata 2);
4. :func:`condense` into ``min 1/2 du'P du + q'du  s.t.  l <= A du <= u`` with the cost
   ``1/2 (e'Qe + du'R du)`` and the row layout of :mod:`slmpcgen.formulations.layout`;
5. solve with OSQP (warm-started) and apply ``u_k = u_{k-1} + du_0``.

Every intermediate is returned in a :class:`StepResult`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.linalg
import scipy.sparse as sparse

from slmpcgen.arrays import Array, Mask
from slmpcgen.errors import SimulationError
from slmpcgen.formulations.layout import QpLayout, make_layout
from slmpcgen.formulations.scaling import physical_increments, scale_condensed
from slmpcgen.formulations.stages import CondensedQP, Discretization, Linearization, Prediction
from slmpcgen.formulations.terminal import condensed_terms, terminal_terms
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec, SolverSettings
from slmpcgen.model.symbolic import build_symbolic

#: OSQP's infinity (double build): bounds beyond it are treated as absent.
OSQP_INFTY = 1.0e30
#: OSQP statuses after which the returned iterate is used.
USABLE = frozenset({"solved", "solved inaccurate", "maximum iterations reached"})
#: The status of a QP OSQP would refuse (see :func:`osqp_refuses`): it is never given to it.
DATA_INVALID = "problem data invalid"


def osqp_refuses(q: Array, low: Array, up: Array, px: Array, ax: Array) -> bool:
    """Whether OSQP's data validation would refuse this data (a non-finite entry, or a row
    with ``l > u`` after clamping to +-OSQP_INFTY). OSQP's Python ``update`` then prints a C
    error, keeps the previous QP and a following ``solve`` returns that QP's solution as
    "solved"; the generated C returns ERR_SOLVER there. Checked before every setup or update."""
    finite = all(np.all(np.isfinite(v)) for v in (q, px, ax))
    bounds_nan = np.any(np.isnan(low)) or np.any(np.isnan(up))
    return bool(not finite or bounds_nan or np.any(low > up))


@dataclass(frozen=True)
class StepResult:
    """Everything one reference control step computed."""

    linearization: Linearization
    discretization: Discretization
    prediction: Prediction
    qp: CondensedQP
    du: Array  # the solution used (zeros when the solver returned nothing usable)
    status: str
    iterations: int
    u: Array  # the input to apply, clipped to the input bounds
    solve_seconds: float = field(compare=False)


def linearize(model: NumericModel, x: Array, u_op: Array) -> Linearization:
    """Linearize dynamics, outputs and constraint functions at ``(x, u_op)`` (errata 4)."""
    dyn = model.linearize_dynamics(x, u_op)
    out = model.linearize_outputs(x, u_op)
    con = model.linearize_constraints(x, u_op)
    return Linearization(
        x_op=x.copy(), u_op=u_op.copy(), xdot=dyn.value,
        A_c=dyn.jac_x, B_c=dyn.jac_u, K_c=dyn.value - dyn.jac_x @ x - dyn.jac_u @ u_op,
        C_c=out.jac_x, D_c=out.jac_u, y_c=out.value - out.jac_x @ x - out.jac_u @ u_op,
        G_c=con.jac_x, H_c=con.jac_u, g_c=con.value - con.jac_x @ x - con.jac_u @ u_op)


def discretize(lin: Linearization, sample_time: float) -> Discretization:
    """Exact zero-order-hold discretization by the augmented matrix exponential (errata 3)."""
    nx, nu = lin.B_c.shape
    aug = np.zeros((nx + nu + 1, nx + nu + 1))
    aug[:nx, :nx] = lin.A_c
    aug[:nx, nx:nx + nu] = lin.B_c
    aug[:nx, nx + nu] = lin.K_c
    e = scipy.linalg.expm(aug * sample_time)
    return Discretization(A_d=e[:nx, :nx], B_d=e[:nx, nx:nx + nu], K_d=e[:nx, nx + nu])


def predict(layout: QpLayout, lin: Linearization, disc: Discretization, x0: Array,
            u_prev: Array) -> Prediction:
    """Prediction matrices in input increments by the step-response recursion.

    ``x_{i+1} = A_d x_i + B_d u_i + K_d`` with ``u_i = u_prev + du_0 + ... + du_i``, so the
    sensitivity of ``x_{i+1}`` to ``du_l`` is ``A_d dx_i/ddu_l + B_d [l <= i]``.
    """
    n, nx, nu = layout.horizon, layout.nx, layout.nu
    A, B = disc.A_d, disc.B_d
    Sx = np.zeros((n, nx, n, nu))
    x_free = np.zeros((n, nx))
    state, sens = x0, np.zeros((nx, n, nu))
    for i in range(n):
        state = A @ state + B @ u_prev + disc.K_d
        sens = np.einsum("ab,blm->alm", A, sens)
        sens[:, : i + 1, :] += B[:, None, :]
        x_free[i], Sx[i] = state, sens

    def affine_map(J_x: Array, J_u: Array, c: Array) -> tuple[Array, Array]:
        """Stack ``J_x x_i + J_u u_{i-1} + c`` over ``i = 1..N`` (see :mod:`.layout`)."""
        rows = J_x.shape[0]
        S = np.einsum("ab,iblm->ialm", J_x, Sx)
        free = x_free @ J_x.T + J_u @ u_prev + c
        for i in range(1, n + 1):
            S[i - 1, :, :i, :] += J_u[:, None, :]
        return S.reshape(n * rows, n * nu), free.reshape(n * rows)

    Sy, y_free = affine_map(lin.C_c, lin.D_c, lin.y_c)
    Sg, g_free = affine_map(lin.G_c, lin.H_c, lin.g_c)
    return Prediction(Sx=Sx.reshape(n * nx, n * nu), x_free=x_free.reshape(n * nx),
                      Sy=Sy, y_free=y_free, Sg=Sg, g_free=g_free)


def condense(layout: QpLayout, pred: Prediction, preview: Array, u_prev: Array,
             terminal: tuple[Array, Array] | None = None) -> CondensedQP:
    """The QP in increments: cost ``1/2 (e'Qe + du'R du)``, ``e = y - r``, and the rows of
    :mod:`slmpcgen.formulations.layout` (input bounds as rows on ``u_prev + sum du``, errata 5);
    ``terminal``: the LQR terminal term ``(H, h)`` on ``z_N`` (:mod:`.terminal`)."""
    n, nu = layout.horizon, layout.nu
    q_diag = output_weight_diagonal(layout)
    r_diag = np.tile(layout.input_rate_weights, n)
    preview = np.asarray(preview, dtype=float).reshape(n, layout.nr)
    error_free = pred.y_free - preview[:, :layout.ny].reshape(-1)
    P = pred.Sy.T @ (q_diag[:, None] * pred.Sy) + np.diag(r_diag)
    q = pred.Sy.T @ (q_diag * error_free)
    P, q = add_input_cost(layout, P, q, preview, u_prev)
    if terminal is not None:
        nx = layout.nx
        p_add, q_add = condensed_terms(terminal, pred.Sx[-nx:], pred.x_free[-nx:], u_prev)
        P, q = P + p_add, q + q_add

    g_low = np.tile(layout.g_lower, n) - pred.g_free
    g_up = np.tile(layout.g_upper, n) - pred.g_free
    bounded = list(layout.bounded_inputs)
    cumulative = np.kron(np.tril(np.ones((n, n))), np.eye(nu))  # u_i - u_prev = cumulative du
    rows = [i * nu + b for i in range(n) for b in bounded]
    u_low = np.tile(np.asarray(layout.u_lower)[bounded] - u_prev[bounded], n)
    u_up = np.tile(np.asarray(layout.u_upper)[bounded] - u_prev[bounded], n)
    A = np.vstack([pred.Sg, cumulative[rows]])
    qp = CondensedQP(P=0.5 * (P + P.T), q=q, A=A, l=np.concatenate([g_low, u_low]),
                     u=np.concatenate([g_up, u_up]))
    return scale_condensed(layout, soften(layout, qp) if layout.n_soft else qp)


def terminal_at(layout: QpLayout, lin: Linearization, disc: Discretization, preview: Array,
                zbar: Array) -> tuple[Array, Array] | None:
    """The LQR terminal term ``(H, h)`` about ``zbar`` with the last reference row, or None
    without ``mpc.terminal``."""
    if layout.terminal_cost is None:
        return None
    last = np.asarray(preview, dtype=float).reshape(layout.horizon, layout.nr)[-1]
    return terminal_terms(layout.terminal_cost, lin, disc, np.asarray(layout.output_weights),
                          None if layout.input_weights is None else
                          np.asarray(layout.input_weights), last, zbar)


def steady_preview(layout: QpLayout, model: NumericModel, x: Array, u: Array) -> Array:
    """References that ask to stay: the outputs at ``(x, u)`` at every step, and ``u`` as the
    input reference when the inputs are weighted (``N x nr``)."""
    row = np.asarray(model.outputs(x, u), dtype=float)
    if layout.input_weights is not None:
        row = np.concatenate([row, np.asarray(u, dtype=float)])
    return np.tile(row, (layout.horizon, 1))


def output_weight_diagonal(layout: QpLayout) -> Array:
    """``Q`` of the stacked outputs at ``k+1..k+N``: the stage weights, plus the terminal
    weights on the last step."""
    q_diag = np.tile(np.asarray(layout.output_weights, dtype=float), layout.horizon)
    if layout.terminal_weights is not None:
        q_diag[-layout.ny:] += layout.terminal_weights
    return q_diag


def add_input_cost(layout: QpLayout, P: Array, q: Array, preview: Array, u_prev: Array
                   ) -> tuple[Array, Array]:
    """``1/2 sum_i (u_i - u_ref_i)' W (u_i - u_ref_i)``, ``i = 0..N-1``, with
    ``u_i = u_prev + du_0 + ... + du_i`` (the input references are the columns of ``preview``
    after the outputs): ``P += C'WC``, ``q += C'W (u_prev - u_ref)``, ``C`` the cumulative sum."""
    if layout.input_weights is None:
        return P, q
    n, nu = layout.horizon, layout.nu
    cumulative = np.kron(np.tril(np.ones((n, n))), np.eye(nu))
    w = np.tile(np.asarray(layout.input_weights, dtype=float), n)
    offset = np.tile(np.asarray(u_prev, dtype=float), n) - preview[:, layout.ny:].reshape(-1)
    return (P + cumulative.T @ (w[:, None] * cumulative),
            q + cumulative.T @ (w * offset))


def soften(layout: QpLayout, hard: CondensedQP) -> CondensedQP:
    """Add the slacks of the soft constraints to the hard QP (rows of
    :mod:`slmpcgen.formulations.layout`):
    a soft constraint's ``g`` row keeps its lower side with ``+s_k``, its upper side moves to a
    row of group 3 with ``-s_k``, and ``s_k >= 0`` closes the list."""
    n, ns, nd = layout.horizon, layout.n_soft, layout.n_du
    ng = layout.ng
    P = np.zeros((layout.n_var, layout.n_var))
    P[:nd, :nd] = hard.P
    P[nd:, nd:] = np.diag(layout.soft_quadratic)
    q = np.concatenate([hard.q, layout.soft_linear])
    A = np.zeros((layout.n_con, layout.n_var))
    low = np.full(layout.n_con, -np.inf)
    up = np.full(layout.n_con, np.inf)
    A[: layout.soft_rows, :nd] = hard.A
    low[: layout.soft_rows] = hard.l
    up[: layout.soft_rows] = hard.u
    for k, c in enumerate(layout.soft):
        for i in range(n):
            g_row = i * ng + c
            upper = layout.soft_rows + i * ns + k
            A[g_row, nd + k] = 1.0
            A[upper, :nd] = hard.A[g_row]
            A[upper, nd + k] = -1.0
            up[upper], up[g_row] = hard.u[g_row], np.inf
        A[layout.slack_rows + k, nd + k] = 1.0
        low[layout.slack_rows + k] = 0.0
    return CondensedQP(P=P, q=q, A=A, l=low, u=up)


def csc_values(dense: Array, mask: Mask) -> Array:
    """Values of ``dense`` at the structural entries of ``mask``, in CSC (column-major) order."""
    return dense.T[mask.T]


def csc_pattern(mask: Mask, values: Array) -> sparse.csc_matrix:
    """A CSC matrix holding every structural entry explicitly (zeros included)."""
    cols, rows = np.nonzero(mask.T)
    indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=mask.shape[1]))])
    return sparse.csc_matrix((values, rows, indptr), shape=mask.shape)


def check_step_inputs(layout: QpLayout, x: Array, preview: Array) -> None:
    """A reference step's inputs: ``preview`` is ``N x n_y`` and both are finite."""
    if preview.shape != (layout.horizon, layout.nr):
        raise ValueError(f"preview must be {layout.horizon} x {layout.nr}")
    if not np.all(np.isfinite(x)) or not np.all(np.isfinite(preview)):
        raise SimulationError("the measured state or the reference is not finite")


def check_qp_finite(qp: CondensedQP, where: str) -> None:
    """No NaN in the QP and finite ``P``, ``q``, ``A`` (bounds may be infinite)."""
    for name in ("P", "q", "A", "l", "u"):
        value = getattr(qp, name)
        if np.any(np.isnan(value)) or (name in "PqA" and not np.all(np.isfinite(value))):
            raise SimulationError(f"the QP array {name} is not finite {where}")


class ReferenceController:
    """Stateful reference controller: remembers the last input and OSQP's warm start.

    Parameters
    ----------
    spec
        The validated model.
    solver
        OSQP settings; default: the spec's ``solver`` section.
    """

    def __init__(self, spec: ModelSpec, solver: SolverSettings | None = None,
                 model: NumericModel | None = None) -> None:
        self.spec = spec
        self.model = model if model is not None else NumericModel(build_symbolic(spec))
        self.layout = make_layout(spec, self.model)
        self.settings = solver if solver is not None else spec.solver
        self._p_mask = self.layout.p_pattern()
        self._a_mask = self.layout.a_pattern()
        self._solver: osqp.OSQP | None = None
        self.u_prev = np.zeros(spec.nu)
        self.u_lower = np.asarray(self.layout.u_lower)
        self.u_upper = np.asarray(self.layout.u_upper)

    def reset(self, u_prev: Array) -> None:
        """Forget the warm start and set the previously applied input."""
        self._solver = None
        self.u_prev = np.array(u_prev, dtype=float)

    def build_qp(self, x: Array, preview: Array) -> tuple[Linearization, Discretization,
                                                          Prediction, CondensedQP]:
        """Stages 1-4 at the measured state ``x`` with the stored previous input."""
        lin = linearize(self.model, x, self.u_prev)
        disc = discretize(lin, self.layout.sample_time)
        pred = predict(self.layout, lin, disc, x, self.u_prev)
        terminal = terminal_at(self.layout, lin, disc, preview, np.concatenate([x, self.u_prev]))
        return lin, disc, pred, condense(self.layout, pred, preview, self.u_prev, terminal)

    def step(self, x: Array, preview: Array) -> StepResult:
        """One control step: ``preview`` holds the references at ``k+1..k+N`` (N x n_y)."""
        x = np.asarray(x, dtype=float)
        preview = np.asarray(preview, dtype=float)
        check_step_inputs(self.layout, x, preview)
        try:
            lin, disc, pred, qp = self.build_qp(x, preview)
        except np.linalg.LinAlgError:
            raise SimulationError("the mass matrix is singular at the measured state") from None
        check_qp_finite(qp, "at the measured state (the model is undefined there)")
        start = time.perf_counter()
        du, status, iterations = self.solve_qp(qp)
        du = physical_increments(self.layout, du)  # mpc.scaling: the QP's du_hat
        elapsed = time.perf_counter() - start
        u = np.clip(self.u_prev + du[: self.layout.nu], self.u_lower, self.u_upper)
        self.u_prev = u
        return StepResult(lin, disc, pred, qp, du, status, iterations, u.copy(), elapsed)

    def solve_qp(self, qp: CondensedQP) -> tuple[Array, str, int]:
        """Solve ``qp`` with this controller's OSQP (set up at the first call, then updated and
        warm-started): the solution (zeros when unusable), OSQP's status and iterations."""
        px = csc_values(qp.P, self._p_mask)
        ax = csc_values(qp.A, self._a_mask)
        low = np.maximum(qp.l, -OSQP_INFTY)
        up = np.minimum(qp.u, OSQP_INFTY)
        if osqp_refuses(qp.q, low, up, px, ax):  # held, as the C's ERR_SOLVER
            return np.zeros(self.layout.n_var), DATA_INVALID, 0
        if self._solver is None:
            self._solver = osqp.OSQP()
            s = self.settings
            self._solver.setup(
                csc_pattern(self._p_mask, px), qp.q, csc_pattern(self._a_mask, ax), low, up,
                eps_abs=s.eps_abs, eps_rel=s.eps_rel, max_iter=s.max_iter, verbose=False,
                warm_starting=True, polishing=False)
        else:
            self._solver.update(q=qp.q, l=low, u=up, Px=px, Ax=ax)
        result = self._solver.solve(raise_error=False)
        status = str(result.info.status)
        x = result.x
        if status not in USABLE or x is None or not np.all(np.isfinite(x)):
            return np.zeros(self.layout.n_var), status, int(result.info.iter)
        return np.array(x, dtype=float), status, int(result.info.iter)
