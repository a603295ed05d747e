"""The sparse (stage-wise) formulation: the same QP as the condensed one, kept in stages.

The condensed formulation eliminates the states: its Hessian holds products ``A_d^j`` up to
``j = N``, so on an unstable plant over a long horizon its condition grows like
``|lambda_max(A_d)|^{2N}`` and no solver in double can use it (a double inverted pendulum at
N = 100 reaches 1e33). Here every stage keeps its own variables,

``z_i = [x_{k+i}; u_{k+i-1}]`` (``i = 0..N``, ``z_0`` measured and held) and ``v_i = du_i``
(``i = 0..N-1``), with ``z_{i+1} = [[A_d, B_d], [0, I]] z_i + [B_d; I] v_i + [K_d; 0]``,

so the equality constraints are the one-step dynamics and no power of ``A_d`` is formed. The
cost and the constraints are the condensed formulation's, stage by stage (the outputs and
constraint functions at step ``i`` see ``x_{k+i}`` and ``u_{k+i-1}``, i.e. ``z_i``, see
:mod:`slmpcgen.formulations.layout`): for every ``du`` the two objectives differ by a constant
and the feasible sets are the same, so both have the same minimizer (a test checks both).

Soft constraints (:func:`soften_stages`). The condensed slack ``s_k`` is one per soft
constraint over the whole horizon (the largest violation), so it couples every stage. Here it
is a constant state of every stage, ``z_i = [x_{k+i}; u_{k+i-1}; s]`` with ``s_{i+1} = s_i``,
set once by an input of stage 0 alone: ``v_0 = [du_0; e]``, ``s_1 = e`` (``z_0``'s ``s`` is
0), and ``v_i = [du_i; e_i]`` for ``i >= 1`` with ``e_i`` entering nothing (weight 1: it is 0
at the optimum, exactly). Each stage carries ``s``'s penalty divided by ``N``
(``linear_k / N``, ``quadratic_k / N``), and its rows: the constraint's lower side with
``+s_k``, its upper side with ``-s_k`` as a row of its own, and ``s_k >= 0``. The QP is the
condensed one's again (same minimizer, ``s`` included), and its structure is stage-wise: the
Riccati recursion treats stage 0's wider input like any other.

Along the plan (modes ltv and sqp, :class:`SparseAlongPlan`, :func:`stage_qp_along`) every
interval of the horizon has its own linearization and discretization, and each stage keeps its
interval's: stage ``i``'s dynamics are interval ``i``'s, the outputs, Hessian and rows of stage
``i + 1`` interval ``i``'s (the condensed LTV QP's placement). The operating states are the
states the previous solution predicted (multiple shooting), not a re-simulation of its inputs.

The numpy reference solves it with its backend's :class:`~slmpcgen.formulations.stages.StageSolver`:
for ``ipm`` (the default) :mod:`slmpcgen.backends.ipm`, a primal-dual interior-point method whose
Newton systems are solved by a Riccati recursion over the stages (``O(N (nx + nu)^3)`` per
iteration); for ``osqp`` OSQP's Python solver on the stacked QP (:func:`stacked_rows`).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.backends.ipm import USABLE, IpmResult, IpmSettings, solve_stage_qp
from slmpcgen.codegen.workspace import Member, reals
from slmpcgen.errors import SimulationError
from slmpcgen.formulations.condensed import check_step_inputs, discretize, linearize, terminal_at
from slmpcgen.formulations.condensed_ltv import (
    LtvStepResult,
    OperatingPoints,
    Plan,
    linearize_intervals,
    planned_inputs,
    rollout_intervals,
    shift_inputs,
)
from slmpcgen.formulations.layout import QpLayout, make_layout
from slmpcgen.formulations.scaling import scale_stage_qp, stage_scales
from slmpcgen.formulations.stages import (
    CondensedQP,
    Discretization,
    Linearization,
    Prediction,
    StageQP,
    StageSolution,
    StageSolver,
)
from slmpcgen.formulations.terminal import augmented, stage_hessian
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec
from slmpcgen.model.symbolic import build_symbolic


def stage_rows(layout: QpLayout, lin: Linearization) -> tuple[Array, Array, Array]:
    """The constraint rows of one stage on ``z_i = [x; u]`` (before :func:`soften_stages`): the
    ``g`` rows ``[G_c, H_c]`` (bounds moved by ``g_c``), then one row per bounded input
    selecting ``u_{k+i-1}[b]``."""
    nx, nu = layout.nx, layout.nu
    bounded = list(layout.bounded_inputs)
    select = np.zeros((len(bounded), nx + nu))
    for row, inp in enumerate(bounded):
        select[row, nx + inp] = 1.0
    rows = np.vstack([np.hstack([lin.G_c, lin.H_c]), select])
    lo = np.concatenate([np.asarray(layout.g_lower) - lin.g_c,
                         np.asarray(layout.u_lower)[bounded]])
    hi = np.concatenate([np.asarray(layout.g_upper) - lin.g_c,
                         np.asarray(layout.u_upper)[bounded]])
    return rows, lo, hi


def stage_data_members(prefix: str, layout: QpLayout, stages: int = 1) -> tuple[Member, ...]:
    """The workspace arrays ``<p>_condense`` of ``sparse.c.j2`` writes: the stage data every
    backend of the sparse formulation reads (``<P>_STAGE_M`` rows, at least 1). ``stages`` is
    how many copies are kept: 1, shared by every stage (mode slmpc), or ``N``, one per interval
    of the horizon (modes ltv and sqp: dynamics stage ``i`` and the Hessian, outputs and rows
    of stage ``i + 1`` at index ``i``)."""
    n, ny = layout.horizon, layout.ny
    nz, nv, m = layout.stage_size, layout.stage_inputs, max(layout.stage_rows, 1)
    each = " (one per interval)" if stages > 1 else ""
    scaled = [("rs", nv, "sparse: R of the stages i >= 1 (mpc.scaling: s_u^2 R; soft: 1 on e)")] \
        if layout.input_scales is not None or layout.n_soft else []
    soft = [("bz0", nz * nv, "sparse, soft: stage 0's Bz, e setting the slacks s")] \
        if layout.n_soft else []
    last = [("qn", nz * nz, "sparse: last stage's Hessian (terminal weights)")] \
        if stages == 1 else []
    affine = [("yc", stages * ny, "sparse: every interval's y_c, for the gradients"),
              ("gc", stages * max(layout.ng, 1), "sparse: every interval's g_c, for the bounds")] \
        if stages > 1 else []
    return reals(prefix, [
        *scaled,
        ("az", stages * nz * nz, f"sparse: Az = [[A_d, B_d], [0, I]]{each}"),
        ("bz", stages * nz * nv, f"sparse: Bz = [B_d; I]{each}"),
        *soft,
        ("bzc", stages * nz, f"sparse: bz = [K_d; 0]{each}"),
        ("z0", nz, "sparse: z_0 = [x; u_prev]"),
        ("cz", stages * ny * nz, f"sparse: Cz = [C_c, D_c], the outputs on z_i{each}"),
        ("qs", stages * nz * nz, "sparse: stage Hessian Q" + (
            " of stages 1..N (the terminal weights on N's)" if stages > 1 else "")),
        *last,
        ("qv", n * nz, "sparse: stage gradients q_1..q_N"),
        ("drow", stages * m * nz, f"sparse: the rows of a stage on z_i{each}"),
        ("dlo", stages * m, "sparse: their lower bounds (-INFTY: absent)"),
        ("dhi", stages * m, "sparse: their upper bounds"),
        *affine,
    ])


def stage_qp(layout: QpLayout, lin: Linearization, disc: Discretization, x0: Array,
             u_prev: Array, preview: Array) -> StageQP:
    """The stage-wise QP of one step linearized once at ``(x0, u_prev)`` (SLMPC)."""
    n = layout.horizon
    terminal = terminal_at(layout, lin, disc, preview, np.concatenate([x0, u_prev]))
    return stage_qp_along(layout, (lin,) * n, (disc,) * n, x0, u_prev, preview, terminal)


def stage_qp_along(layout: QpLayout, lins: Sequence[Linearization],
                   discs: Sequence[Discretization], x0: Array, u_prev: Array, preview: Array,
                   terminal: tuple[Array, Array] | None) -> StageQP:
    """The stage-wise QP of one step with interval ``i``'s own linearization and
    discretization (``i = 0..N-1``): stage ``i``'s dynamics are interval ``i``'s, and the
    outputs, rows and Hessian of stage ``i = 1..N`` (which sees ``z_i``) interval ``i - 1``'s,
    as in the condensed LTV QP (:mod:`slmpcgen.formulations.condensed_ltv`, 3). ``terminal`` is
    the LQR term ``(H, h)`` on ``z_N`` (None without one)."""
    n, nx, nu, ny = layout.horizon, layout.nx, layout.nu, layout.ny
    nz = nx + nu
    preview = np.asarray(preview, dtype=float).reshape(n, layout.nr)
    dynamics = [augmented(d) for d in discs]
    m = layout.ng + len(layout.bounded_inputs)  # stage_rows' rows (the soft ones come later)
    Q = np.zeros((n + 1, nz, nz))
    q = np.zeros((n + 1, nz))
    D = np.zeros((n + 1, m, nz))
    low = np.zeros((n + 1, m))
    up = np.zeros((n + 1, m))
    w_out = np.asarray(layout.output_weights, dtype=float)
    for i in range(1, n + 1):
        lin = lins[i - 1]
        cz = np.hstack([lin.C_c, lin.D_c])
        w = w_out + (np.asarray(layout.terminal_weights) if (
            i == n and layout.terminal_weights is not None) else 0.0)
        Q[i] = stage_hessian(lin, w, layout.input_weights)
        q[i] = cz.T @ (w * (lin.y_c - preview[i - 1, :ny]))
        if layout.input_weights is not None:
            q[i, nx:] -= np.asarray(layout.input_weights, dtype=float) * preview[i - 1, ny:]
        D[i], low[i], up[i] = stage_rows(layout, lin)
    if terminal is not None:  # the LQR cost-to-go beyond the horizon, on z_N
        Q[n] += terminal[0]
        q[n] += terminal[1]
    R = np.tile(np.diag(np.asarray(layout.input_rate_weights, dtype=float)), (n, 1, 1))
    hard = scale_stage_qp(layout, StageQP(
        z0=np.concatenate([x0, u_prev]), A=np.array([d[0] for d in dynamics]),
        B=np.array([d[1] for d in dynamics]), b=np.array([d[2] for d in dynamics]), Q=Q, q=q,
        R=R, D=D, lo=low, hi=up))
    return soften_stages(layout, hard) if layout.n_soft else hard


def soften_stages(layout: QpLayout, hard: StageQP) -> StageQP:
    """Add the soft constraints' slacks ``s`` to the hard stage-wise QP (in its scaled
    variables: the slacks keep scale 1) as the module says: ``s`` a constant part of every
    stage, set by ``e`` of ``v_0``; per stage ``1 / N`` of its penalty and the rows (after the
    hard ones) ``g_c + s_k >= lower`` (row ``c``, its upper side dropped), ``g_c - s_k <=
    upper`` (rows ``m_hard + k``) and ``s_k >= 0`` (rows ``m_hard + n_s + k``)."""
    n, nz0, nv0 = hard.B.shape
    m0, ns = hard.D.shape[1], layout.n_soft
    nz, nv, m = nz0 + ns, nv0 + ns, m0 + 2 * ns
    eye = np.eye(ns)
    A = np.zeros((n, nz, nz))
    A[:, :nz0, :nz0] = hard.A
    A[:, nz0:, nz0:] = eye
    B = np.zeros((n, nz, nv))
    B[:, :nz0, :nv0] = hard.B
    B[0, nz0:, nv0:] = eye  # s_1 = e_0; e_i (i >= 1) enters nothing
    R = np.zeros((n, nv, nv))
    R[:, :nv0, :nv0] = hard.R
    R[1:, nv0:, nv0:] = eye  # e_i of stages i >= 1: 0 at the optimum
    Q = np.zeros((n + 1, nz, nz))
    Q[:, :nz0, :nz0] = hard.Q
    q = np.zeros((n + 1, nz))
    q[:, :nz0] = hard.q
    Q[1:, nz0:, nz0:] = np.diag(np.asarray(layout.soft_quadratic, dtype=float)) / n
    q[1:, nz0:] = np.asarray(layout.soft_linear, dtype=float) / n
    D = np.zeros((n + 1, m, nz))
    D[:, :m0, :nz0] = hard.D
    lo = np.full((n + 1, m), -np.inf)
    hi = np.full((n + 1, m), np.inf)
    lo[:, :m0], hi[:, :m0] = hard.lo, hard.hi
    for k, c in enumerate(layout.soft):
        D[1:, c, nz0 + k] = 1.0  # lower side: g_c + s_k >= lower
        D[1:, m0 + k, :nz0] = hard.D[1:, c]  # upper side: g_c - s_k <= upper
        D[1:, m0 + k, nz0 + k] = -1.0
        hi[1:, m0 + k], hi[1:, c] = hard.hi[1:, c], np.inf
        D[1:, m0 + ns + k, nz0 + k] = 1.0  # s_k >= 0
        lo[1:, m0 + ns + k] = 0.0
    lo[0], hi[0] = 0.0, 0.0  # stage 0 carries no rows
    return StageQP(z0=np.concatenate([hard.z0, np.zeros(ns)]), A=A, B=B,
                   b=np.concatenate([hard.b, np.zeros((n, ns))], axis=1), Q=Q, q=q, R=R, D=D,
                   lo=lo, hi=hi)


def increments(layout: QpLayout, v: Array) -> Array:
    """The input increments ``du`` (``N x nu``) of a stage-wise solution ``v`` (``N x nv``;
    with soft constraints ``v_i = [du_i; e_i]``)."""
    return np.asarray(v, dtype=float).reshape(layout.horizon, -1)[:, :layout.nu]


def stage_objective(qp: StageQP, v: Array, z: Array) -> float:
    """The stage-wise objective at the increments ``v`` (N, nv) and the stages ``z`` (N+1, nz;
    row 0, ``z_0``, carries no cost)."""
    cost = sum(0.5 * v[i] @ qp.R[i] @ v[i] for i in range(v.shape[0]))
    return float(cost + sum(0.5 * z[i] @ qp.Q[i] @ z[i] + qp.q[i] @ z[i]
                            for i in range(1, z.shape[0])))


def stacked_size(horizon: int, nz: int, nv: int, m: int) -> tuple[int, int]:
    """Variables and rows of the stacked QP (:func:`stacked_rows`): ``v`` and ``z`` of every
    stage; the dynamics' ``nz`` equality rows and the ``m`` rows of every stage."""
    return horizon * (nv + nz), horizon * (nz + m)


def stacked_rows(qp: StageQP) -> tuple[Array, Array, Array]:
    """The QP's rows over the variables ``w = [v_0 .. v_{N-1}, z_1 .. z_N]``: the dynamics as
    equality rows (``l = u``), then each stage's rows (``+-inf`` where a side is absent)."""
    n, nz, nv = qp.B.shape
    m = qp.D.shape[1]
    cols = n * nv + n * nz

    def z(i: int) -> slice:
        return slice(n * nv + (i - 1) * nz, n * nv + i * nz)

    dyn = np.zeros((n * nz, cols))
    rhs = np.zeros(n * nz)
    for i in range(n):
        r = slice(i * nz, (i + 1) * nz)
        dyn[r, z(i + 1)] = np.eye(nz)
        dyn[r, i * nv:(i + 1) * nv] = -qp.B[i]
        if i == 0:
            rhs[r] = qp.A[0] @ qp.z0 + qp.b[0]
        else:
            dyn[r, z(i)] = -qp.A[i]
            rhs[r] = qp.b[i]
    rows = np.zeros((n * m, cols))
    for i in range(1, n + 1):
        rows[(i - 1) * m:i * m, z(i)] = qp.D[i]
    return (np.vstack([dyn, rows]), np.concatenate([rhs, qp.lo[1:].reshape(-1)]),
            np.concatenate([rhs, qp.hi[1:].reshape(-1)]))


@dataclass(frozen=True)
class SparseStepResult:
    """What one sparse reference step computed."""

    linearization: Linearization
    discretization: Discretization
    qp: StageQP
    solution: StageSolution
    du: Array  # the increments used (zeros when the solver returned nothing usable)
    status: str
    iterations: int
    u: Array
    solve_seconds: float = field(compare=False)


class IpmStageSolver:
    """The interior-point twin as the reference's solver: warm-started from the last usable
    solution shifted by one stage, as the C of mode ``slmpc`` (``warm``; the along-plan modes
    start cold, :class:`SparseAlongPlan`)."""

    def __init__(self, settings: IpmSettings, warm: bool = True) -> None:
        self.settings = settings
        self.warm = warm
        self._last: IpmResult | None = None

    def reset(self) -> None:
        """Forget the last solution (the next solve starts cold)."""
        self._last = None

    def solve(self, qp: StageQP) -> StageSolution:
        result = solve_stage_qp(qp, self.settings, warm_from=self._last)
        usable = result.status in USABLE and bool(np.all(np.isfinite(result.v)))
        self._last = result if self.warm and usable else None
        return StageSolution(np.asarray(result.v), result.status, result.iterations, usable,
                             np.asarray(result.z))


def backend_stage_solver(spec: ModelSpec, layout: QpLayout) -> StageSolver | None:
    """The stage solver of ``spec``'s backend when it solves the sparse QP (``None``: it does
    not, or it has none of its own)."""
    from slmpcgen.backends.registry import backend, serves  # backends import formulations

    if not serves(spec.solver.backend, "sparse"):
        return None
    return backend(spec.solver.backend, "sparse").stage_solver(spec, layout)


class SparseReferenceController:
    """The numpy reference of the sparse formulation (SLMPC: one linearization per step), with
    the QP solver of the model's backend: the interior-point method the generated C runs
    (:mod:`slmpcgen.backends.ipm`, also when ``settings`` are given), or OSQP's Python solver
    set up as the generated one (backend ``osqp``)."""

    def __init__(self, spec: ModelSpec, model: NumericModel | None = None,
                 settings: IpmSettings | None = None,
                 solver: StageSolver | None = None) -> None:
        self.spec = spec
        self.model = model if model is not None else NumericModel(build_symbolic(spec))
        self.layout = make_layout(spec, self.model)
        self.settings = settings if settings is not None else IpmSettings()
        if solver is None and settings is None:
            solver = backend_stage_solver(spec, self.layout)
        self.solver: StageSolver = solver if solver is not None \
            else IpmStageSolver(self.settings, warm=spec.solver.warm_start)
        self.u_prev = np.zeros(spec.nu)
        self.u_lower = np.asarray(self.layout.u_lower)
        self.u_upper = np.asarray(self.layout.u_upper)

    def reset(self, u_prev: Array) -> None:
        """Set the previously applied input and forget the solver's warm start."""
        self.u_prev = np.array(u_prev, dtype=float)
        self.solver.reset()

    def build_qp(self, x: Array, preview: Array) -> tuple[Linearization, Discretization,
                                                          StageQP]:
        lin = linearize(self.model, x, self.u_prev)
        disc = discretize(lin, self.layout.sample_time)
        return lin, disc, stage_qp(self.layout, lin, disc, x, self.u_prev, preview)

    def step(self, x: Array, preview: Array) -> SparseStepResult:
        x = np.asarray(x, dtype=float)
        preview = np.asarray(preview, dtype=float)
        check_step_inputs(self.layout, x, preview)
        try:
            lin, disc, qp = self.build_qp(x, preview)
        except np.linalg.LinAlgError:
            raise SimulationError("the mass matrix is singular at the measured state") from None
        check_stage_finite(qp, "at the measured state")
        start = time.perf_counter()
        result = self.solver.solve(qp)
        elapsed = time.perf_counter() - start
        _, su = stage_scales(self.layout)  # mpc.scaling: the QP's v_hat
        du = (increments(self.layout, result.v) * su).reshape(-1) if result.usable \
            else np.zeros(self.layout.n_du)
        u = np.clip(self.u_prev + du[: self.layout.nu], self.u_lower, self.u_upper)
        self.u_prev = u
        return SparseStepResult(lin, disc, qp, result, du, result.status, result.iterations,
                                u.copy(), elapsed)


def check_stage_finite(qp: StageQP, where: str) -> None:
    """A :class:`SimulationError` when an array of ``qp`` is not finite (``where``: at which
    point the model was evaluated)."""
    for name in ("A", "B", "b", "Q", "q", "R", "D"):
        if not np.all(np.isfinite(getattr(qp, name))):
            raise SimulationError(f"the QP array {name} is not finite {where}")


class SparseAlongPlan:
    """The stage-wise QP along the plan (modes ltv and sqp of the sparse formulation, the
    :class:`~slmpcgen.formulations.condensed_ltv.AlongPlanQp` of their references).

    Operating points (:func:`plan_points`): the inputs are the condensed LTV mode's (the
    plan's, shifted by a sample), but the states are the ones the plan's QP solution
    predicted, ``x_{k+1+i|k}``, not a re-simulation of its inputs: the stages keep every
    interval's model apart (multiple shooting: ``bz_i`` carries each interval's own offset),
    so its points need not be a trajectory of the model, and on an unstable plant an open-loop
    run of the plan's inputs over the horizon diverges (the double inverted pendulum, N = 100:
    states of 26 rad within 20 steps, NaN soon after) where the predicted states stay on the
    stabilized trajectory. Every interval is linearized and discretized at its point, the
    stages built from them (:func:`stage_qp_along`) and solved by the backend's stage solver,
    cold-started. No product of the intervals' ``A_d,i`` is formed."""

    def __init__(self, spec: ModelSpec, model: NumericModel, layout: QpLayout,
                 solver: StageSolver | None = None) -> None:
        self.model, self.layout = model, layout
        if solver is None:
            solver = backend_stage_solver(spec, layout)
        self.solver: StageSolver = solver if solver is not None \
            else IpmStageSolver(IpmSettings(), warm=False)

    def reset(self, u_prev: Array) -> None:
        """Forget the solver's warm start (the interior-point method keeps none here)."""
        self.solver.reset()

    def _stages(self, x: Array, u_prev: Array, preview: Array, plan: Plan | None, shift: bool
                ) -> tuple[OperatingPoints, tuple[Linearization, ...],
                           tuple[Discretization, ...], StageQP]:
        layout = self.layout
        try:
            if plan is None:  # cold: every interval at (x, u_prev), SLMPC's model
                points, lins, discs = rollout_intervals(
                    self.model, layout.sample_time, x, np.tile(u_prev, (layout.horizon, 1)),
                    False, layout.integrator, layout.rk4_steps)
            else:
                points = plan_points(x, plan, shift)
                lins, discs = linearize_intervals(self.model, layout.sample_time, points,
                                                  layout.integrator, layout.rk4_steps)
        except np.linalg.LinAlgError:
            raise SimulationError("the mass matrix is singular at an operating point of the "
                                  "horizon") from None
        # the terminal term about the last operating point, with its interval's model
        terminal = terminal_at(layout, lins[-1], discs[-1], preview,
                               np.concatenate([points.x[-1], points.u[-1]]))
        return points, lins, discs, stage_qp_along(layout, lins, discs, x, u_prev, preview,
                                                   terminal)

    def build(self, x: Array, u_prev: Array, preview: Array, plan: Plan | None, shift: bool
              ) -> tuple[Linearization, Discretization, Prediction | None,
                         CondensedQP | StageQP]:
        _, lins, discs, qp = self._stages(x, u_prev, preview, plan, shift)
        return lins[0], discs[0], None, qp

    def attempt(self, x: Array, u_prev: Array, preview: Array, plan: Plan | None,
                shift: bool) -> LtvStepResult:
        layout = self.layout
        points, lins, discs, qp = self._stages(x, u_prev, preview, plan, shift)
        check_stage_finite(qp, "(the model is undefined at an operating point of the horizon)")
        begin = time.perf_counter()
        result = self.solver.solve(qp)
        elapsed = time.perf_counter() - begin
        sx, su = stage_scales(layout)  # mpc.scaling: the QP's v_hat, z_hat
        du = (increments(layout, result.v) * su).reshape(-1) if result.usable \
            else np.zeros(layout.n_du)
        u = np.clip(u_prev + du[: layout.nu], layout.u_lower, layout.u_upper)
        following = None
        if result.usable and result.z is not None:
            inputs = planned_inputs(du, u_prev, np.asarray(layout.u_lower),
                                    np.asarray(layout.u_upper))
            states = result.z[1:, :layout.nx] * sx[:layout.nx]
            following = Plan(u=inputs, x_next=states[0].copy(), states=states)
        return LtvStepResult(points, lins, discs, None, qp, du, result.status,
                             result.iterations, u.copy(), following, elapsed)


def plan_points(x: Array, plan: Plan, shift: bool) -> OperatingPoints:
    """The operating points along a sparse plan (:class:`SparseAlongPlan`): shifted (the
    previous step's plan), interval ``i`` at the state the plan predicted for it,
    ``plan.states[i]``, and the input ``plan.u[i+1]`` (the last repeated); as it is (mode
    sqp's later iterations), interval 0 at the measurement ``x`` and interval ``i`` at
    ``plan.states[i-1]``, with ``plan.u[i]``."""
    if plan.states is None:
        raise ValueError("plan_points: a plan without its predicted states (a condensed one)")
    if shift:
        return OperatingPoints(x=np.array(plan.states, dtype=float), u=shift_inputs(plan),
                               warm=True)
    return OperatingPoints(x=np.vstack([np.asarray(x, dtype=float), plan.states[:-1]]),
                           u=np.array(plan.u, dtype=float), warm=True)
