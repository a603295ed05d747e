"""The numpy reference of the LTV mode: linearize along the previous plan, condense the
time-varying model.

SLMPC (:mod:`slmpcgen.formulations.condensed`) linearizes once, at ``(x_k, u_{k-1})``, and predicts
the whole
horizon with that one model. The LTV mode linearizes and discretizes each of the ``N`` intervals
of the horizon at its own operating point, taken from the previous step's plan, and condenses
the time-varying model into the same QP: the same variables (input increments ``du``), the same
cost and the same rows and structural pattern (:mod:`slmpcgen.formulations.layout`), so every
solver backend
applies unchanged. This module is the oracle a generated-C LTV step is checked against, stage
by stage; it is written so that the C can follow it loop by loop.

Notation as in ``docs/method.md``: ``N`` horizon, ``u_prev = u_{k-1}`` the input applied last,
``u_{k+i} = u_prev + du_0 + ... + du_i``; interval ``i = 0..N-1`` runs from ``t_{k+i}`` to
``t_{k+i+1}`` under the input ``u_{k+i}``.

1. Operating points (:func:`shift_inputs`, :func:`rollout_intervals`)
-----------------------------------------------------------------------
Interval ``i`` is linearized at ``(xbar_i, ubar_i)``.

The *plan* a step leaves behind (:class:`Plan`) is the input sequence of its solution,
``plan.u[j] = clip(u_prev + du_0 + ... + du_j, u_min, u_max)``, ``j = 0..N-1`` (``plan.u[0]`` is
the input applied at ``k``; the clipping only removes the solver's tolerance-sized bound
violations, as for the applied input). At the next step it is shifted by one sample:

* inputs: ``ubar_i = plan.u[i+1]``, the input the plan meant to apply over that same interval
  (``u_{k+1+i}``), ``i = 0..N-2``, and ``ubar_{N-1} = plan.u[N-1]``, the last one repeated
  (the plan has no input beyond its horizon);
* states: the response to these inputs from the state the plan predicted for ``t_k``,
  ``xbar_0 = plan.x_next = A_d,0 x_{k-1} + B_d,0 u_{k-1} + K_d,0`` (interval 0 of the step that
  made the plan, from its measurement under the input it applied), computed interval by
  interval with the models themselves: for ``i = 0..N-2`` linearize and discretize interval
  ``i`` at ``(xbar_i, ubar_i)`` (stage 2) and set ``xbar_{i+1} = A_d,i xbar_i + B_d,i ubar_i +
  K_d,i``.

None of this needs the new measurement ``x_k``: it is the real-time-iteration split. The
generated C's ``<name>_prepare`` computes the operating points, every interval's matrices, the
blocks of 3 and ``P`` of 4 (and the active-set solver's factorization of ``P``) between two
samples; ``<name>_feedback`` only what ``x_k`` and the references enter: the free response of
3 from ``x_k``, ``q`` and the bounds, the solve and the plan. The prediction itself still starts
at the measurement: ``x_k`` enters the QP exactly, only the points the model is linearized at
come from one sample earlier. They differ from the measured trajectory by the one-step
prediction error (on the VSA 16 s run, ``|plan.x_next - x_k|`` at most 6e-7 in the rates, the
closed-loop psi RMSE 1.74842 deg against 1.74842 deg from ``xbar_0 = x_k``).

Each such state step is the exact solution of the ODE linearized at its own start (an
exponential Rosenbrock-Euler step, local error ``O(T_s^3)``; with ``mpc.integrator: rk4`` the
RK4 map of :mod:`slmpcgen.formulations.integrators` instead), so it needs no linearization
besides the ``N`` the prediction needs anyway: it costs ``N - 1`` matrix-vector products.
Along the points the time-varying prediction of 3 is exact: from ``xbar_0`` at the increments
that reproduce ``ubar`` it returns ``xbar``.

Cold start (first step, after :meth:`LtvReferenceController.reset`, and after a solve whose
status was not usable): there is no plan, and every interval is linearized at the measured
state and the held input, ``(xbar_i, ubar_i) = (x_k, u_prev)`` (so the C's feedback does it
all, there is nothing to prepare, and it linearizes once): the QP is exactly SLMPC's. The
free response along the held input is not used as operating points: after a hostile step the
held input can sit far from the equilibrium of ``x_k`` (on VSA ``(-0.48, 2.56, -0.92)`` A at
rest), its free response then leaves the region where the model was meant to be used, and the
QP linearized along it was infeasible where SLMPC's is not, at every later step alike (the
held input does not change on an error; ``tests/test_c_safety.py`` found it).

Why the input of the same interval (``u_{k+1+i}``) and not the one before it (``u_{k+i}``,
which would put interval 0 at SLMPC's ``u_prev``): if the new solution follows the shifted plan,
each interval's state *and* input are then at their operating point, so the linearization error
vanishes; with the input of the previous interval each interval is off by its own increment,
and the states are simulated under inputs one sample late: the VSA psi RMSE becomes 1.7590 deg,
worse than SLMPC's 1.7509 (1.7485 with the same interval's input).

Why the states are re-simulated rather than all taken from the previous step's linear
prediction (the plain RTI shift, ``xbar_i = x_{k+i|k-1}``): both cost the same ``N``
linearizations, but the plan then needs only the ``N n_u`` inputs and one state, warm and cold
start are one loop, and the points are closer to the nonlinear trajectory of the planned
inputs. (The measurements below were taken with ``xbar_0 = x_k``, before the split.) Measured
on the VSA 16 s run (``examples/vsa_reaction_wheel.yaml``, OSQP at the file's settings, every
10th step): the largest error of the points against a DOP853 simulation of the same inputs from
``x_k``, relative to each state's largest magnitude in the run, has median 2.6e-6 and worst
1.0e-3 re-simulated, 2.9e-6 and 0.27 with the shifted linear prediction (SLMPC's single model:
1.2e-3 and 0.38). The closed-loop psi RMSE is the same to 1e-4 deg either way (1.7485 and
1.7484 deg, SLMPC 1.7509 deg), but with the shifted linear prediction two QPs end ``solved
inaccurate`` at ``max_iter``, none re-simulated.

Outputs and constraint functions at step ``k+i`` (``i = 1..N``) are ``h(x_{k+i}, u_{k+i-1})``
(:mod:`slmpcgen.formulations.layout`): they are linearized at the operating point of the interval
that ends
there, ``(xbar_{i-1}, ubar_{i-1})``. So one call of the existing linearization stage per interval
(dynamics, outputs and constraint functions at one point, as the C ``_linearize`` does) gives
everything, and no point beyond the horizon is needed. The input part is at the row's own
planned input; the state part is one sample early, which is exact for outputs and constraints
affine in the state (every output and constraint of the four examples: states and spring
compressions) and otherwise adds a linearization error of ``O(|xbar_i - xbar_{i-1}|^2)``, i.e.
``O(T_s^2)``.

2. Linearization and discretization (:func:`linearize_intervals`)
-----------------------------------------------------------------
For each interval ``i``: :func:`slmpcgen.formulations.condensed.linearize` at ``(xbar_i, ubar_i)``
gives
``A_c,i, B_c,i, K_c,i, C_c,i, D_c,i, y_c,i, G_c,i, H_c,i, g_c,i`` and
:func:`slmpcgen.formulations.condensed.discretize` (zero-order hold, augmented ``expm``, exact for
singular
``A_c``) gives ``A_d,i, B_d,i, K_d,i``: the SLMPC stages, called once per interval. In the
controller the calls are sequential (interval ``i+1``'s state comes from interval ``i``'s
discretization, see 1); :func:`linearize_intervals` does the same at given points.

3. Time-varying prediction (:func:`predict_ltv`)
------------------------------------------------
``x_{k+i+1} = A_d,i x_{k+i} + B_d,i u_{k+i} + K_d,i`` from ``x_k`` (measured). Every predicted
state is affine in ``du``, ``x_{k+i} = xf_i + sum_{l < i} Gamma_{i,l} du_l``, by the recursion

```text
xf_0 = x_k,            xf_{i+1} = A_d,i xf_i + B_d,i u_prev + K_d,i           i = 0..N-1
Gamma_{i+1,l} = A_d,i Gamma_{i,l} + B_d,i   (l < i),    Gamma_{i+1,i} = B_d,i
```

(``Gamma_{i,l} = 0`` for ``l >= i``: the blocks are lower triangular, ``N (N+1)/2`` of them,
``n_x x n_u`` each). Block row ``i+1`` depends only on block row ``i``, so a C implementation
keeps one block row (``N`` blocks, updated in place with one ``n_x x n_u`` temporary) and
consumes it at once for the output and constraint blocks:

```text
Y_{i,l} = C_c,i-1 Gamma_{i,l} + D_c,i-1  (l < i),  yf_i = C_c,i-1 xf_i + D_c,i-1 u_prev + y_c,i-1
E_{i,l} = G_c,i-1 Gamma_{i,l} + H_c,i-1  (l < i),  gf_i = G_c,i-1 xf_i + H_c,i-1 u_prev + g_c,i-1
```

for ``i = 1..N`` (``D`` enters every ``l <= i-1`` because ``u_{k+i-1}`` contains
``du_0..du_{i-1}``). Only ``Y`` and ``E`` (``N (N+1)/2`` blocks each, ``n_y x n_u`` and
``n_g x n_u``) need to be stored. SLMPC's blocks are Toeplitz (``Gamma_{i,l}`` depends on
``i - l`` only); these are not, which is the only structural difference.

4. Condensed QP (:func:`condense_ltv`)
--------------------------------------
The same QP as :func:`slmpcgen.formulations.condensed.condense`, ``min 1/2 du'P du + q'du``,
``l <= A du <= u``, from the cost ``1/2 (e'Qe + du'R du)``, ``e = y - r``:

```text
P_(l,m) = sum_{i = m+1}^{N} Y_{i,l}' Q_w Y_{i,m} + [l = m] R_w       l <= m   (upper triangle)
q_l     = sum_{i = l+1}^{N} Y_{i,l}' Q_w (yf_i - r_i)
A: g row block i (step k+i) holds E_{i,l} in column block l < i; input rows as SLMPC
l, u: g rows g_min - gf_i, g_max - gf_i; input rows u_min - u_prev, u_max - u_prev
```

with ``Q_w = diag(output_weights)``, ``R_w = diag(input_rate_weights)``. ``P`` costs
``O(N^3 n_y n_u^2 / 6)`` multiply-adds this way (28 k for the VSA example): no dense product
with the zero blocks. With every operating point at ``(x_k, u_prev)`` all intervals share
SLMPC's model and this QP *is* SLMPC's (``tests/test_ltv_reference.py`` checks ``1e-12``).

5. Solve, apply, store the plan (:class:`LtvReferenceController`)
-----------------------------------------------------------------
Solved exactly as the SLMPC reference solves its QP (OSQP, same set-up, warm start and fallback
``du = 0``); ``u_k = clip(u_prev + du_0, u_min, u_max)``. What is kept for the next step is the
input sequence of the solution (:class:`Plan`), i.e. the inputs of the linear prediction the QP
optimized, the standard real-time-iteration / LTV choice, and cheap: ``N n_u`` numbers, a
running sum of ``du``, and the state it predicts at the next sample (``n_x`` numbers, 1). Its
other states are not stored but re-simulated from that one (1), which gives a trajectory
consistent with the model to the accuracy of the interval's integrator at no extra
linearization. When the solver's status is not usable the held input is
applied and no plan is stored, so the next step starts cold: a failed QP may come from a bad
plan, and the cold start is the fallback closest to SLMPC. A step along a plan that fails is
first tried once more cold, at the same measurement: the plan's predicted state is where the
intervals start, and a measurement that jumped away from it (a disturbance, a re-initialized
estimator) can make that linearization's QP infeasible where the cold one is not.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.errors import SimulationError
from slmpcgen.formulations.condensed import (
    USABLE,
    ReferenceController,
    add_input_cost,
    check_qp_finite,
    check_step_inputs,
    discretize,
    linearize,
    output_weight_diagonal,
    soften,
    terminal_at,
)
from slmpcgen.formulations.integrators import rk4_discretize
from slmpcgen.formulations.layout import QpLayout, make_layout
from slmpcgen.formulations.scaling import physical_increments, scale_condensed
from slmpcgen.formulations.stages import (
    CondensedQP,
    Discretization,
    Linearization,
    Prediction,
    StageQP,
)
from slmpcgen.formulations.terminal import condensed_terms
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import Integrator, ModelSpec, SolverSettings
from slmpcgen.model.symbolic import build_symbolic


@dataclass(frozen=True)
class OperatingPoints:
    """Where each interval ``i = 0..N-1`` of the horizon is linearized (module docstring, 1)."""

    x: Array  # (N, n_x): x[0] is the measured state
    u: Array  # (N, n_u)
    warm: bool  # True: inputs shifted from the previous plan; False: the held input (cold)


@dataclass(frozen=True)
class Plan:
    """What a step leaves for the next: its solution's inputs ``u_k .. u_{k+N-1}``."""

    u: Array  # (N, n_u): u[j] = clip(u_prev + du_0 + ... + du_j); u[0] is the applied input
    #: The state it predicts at the next sample, ``A_d,0 x_k + B_d,0 u[0] + K_d,0`` (interval
    #: 0's discretization of the step that made it): the next step's first operating state.
    x_next: Array
    #: The sparse formulation's plan also keeps the states its QP solution predicts,
    #: ``x_{k+1} .. x_{k+N}`` (``(N, n_x)``; ``states[0]`` is ``x_next``): the next step's
    #: operating states (:mod:`slmpcgen.formulations.sparse`). None in the condensed one, which
    #: re-simulates them.
    states: Array | None = None


@dataclass(frozen=True)
class LtvPrediction:
    """The time-varying prediction in block form (module docstring, 3).

    Block arrays are indexed ``[i-1, l]`` for step ``k+i`` (``i = 1..N``) and increment ``du_l``;
    blocks with ``l >= i`` are structurally zero (stored as zeros here, not stored in C).
    """

    gamma: Array  # (N, N, n_x, n_u): d x_{k+i} / d du_l
    x_free: Array  # (N, n_x): x_{k+i} for du = 0
    y_blocks: Array  # (N, N, n_y, n_u): d y_{k+i} / d du_l
    y_free: Array  # (N, n_y)
    g_blocks: Array  # (N, N, n_g, n_u): d g_{k+i} / d du_l
    g_free: Array  # (N, n_g)

    def dense(self) -> Prediction:
        """The same prediction stacked time-major, as
        :func:`slmpcgen.formulations.condensed.predict`
        returns it (``free + S @ du``)."""

        def stack(blocks: Array) -> Array:
            n, _, rows, nu = blocks.shape
            return blocks.transpose(0, 2, 1, 3).reshape(n * rows, n * nu)

        return Prediction(Sx=stack(self.gamma), x_free=self.x_free.reshape(-1),
                          Sy=stack(self.y_blocks), y_free=self.y_free.reshape(-1),
                          Sg=stack(self.g_blocks), g_free=self.g_free.reshape(-1))


@dataclass(frozen=True)
class LtvStepResult:
    """Everything one LTV reference control step computed."""

    points: OperatingPoints
    linearizations: tuple[Linearization, ...]  # one per interval, at points.x[i], points.u[i]
    discretizations: tuple[Discretization, ...]
    #: The condensed prediction (None in the sparse formulation, which keeps the stages).
    prediction: LtvPrediction | None
    qp: CondensedQP | StageQP
    du: Array  # the solution used (zeros when the solver returned nothing usable)
    status: str
    iterations: int
    u: Array  # the input to apply, clipped to the input bounds
    plan: Plan | None  # kept for the next step; None after an unusable solve (cold restart)
    solve_seconds: float = field(compare=False)


class _StepOutcome(Protocol):
    """What the retry rule reads of one attempt of a step (an LTV or an SQP result)."""

    @property
    def status(self) -> str: ...

    @property
    def u(self) -> Array: ...

    @property
    def plan(self) -> Plan | None: ...


Outcome = TypeVar("Outcome", bound=_StepOutcome)


def shift_inputs(plan: Plan) -> Array:
    """Operating inputs one step after ``plan`` was made: ``plan.u[1:]``, the last repeated."""
    return np.vstack([plan.u[1:], plan.u[-1:]])


def interval(model: NumericModel, sample_time: float, x: Array, u: Array,
             integrator: Integrator = "exact", rk4_steps: int = 1
             ) -> tuple[Linearization, Discretization, Array]:
    """One interval at its operating point ``(x, u)``: the linearization (outputs and
    constraint functions at the point), the interval's discretization by ``integrator``
    (:mod:`slmpcgen.formulations.integrators`) and the next operating state."""
    lin = linearize(model, x, u)
    if integrator == "rk4":
        disc, following = rk4_discretize(model, x, u, sample_time, rk4_steps)
        return lin, disc, following
    disc = discretize(lin, sample_time)
    return lin, disc, disc.A_d @ x + disc.B_d @ u + disc.K_d


def rollout_intervals(model: NumericModel, sample_time: float, x: Array, inputs: Array,
                      warm: bool, integrator: Integrator = "exact", rk4_steps: int = 1
                      ) -> tuple[OperatingPoints, tuple[Linearization, ...],
                                 tuple[Discretization, ...]]:
    """Linearize and discretize interval ``i`` at ``(xbar_i, inputs[i])``, with ``xbar_0 = x``
    and ``xbar_{i+1}`` the interval's step from there (``A_d,i xbar_i + B_d,i inputs[i] +
    K_d,i``: exponential Euler, or the RK4 map; module docstring, 1). Cold (``warm`` False,
    the held input everywhere) every interval is at ``(x, inputs[0])``: SLMPC's model."""
    if not warm:
        lin, disc, _ = interval(model, sample_time, np.array(x, dtype=float), inputs[0],
                                integrator, rk4_steps)
        n = len(inputs)
        points = OperatingPoints(x=np.tile(np.asarray(x, dtype=float), (n, 1)),
                                 u=np.array(inputs, dtype=float), warm=False)
        return points, (lin,) * n, (disc,) * n
    xs = [np.array(x, dtype=float)]
    lins: list[Linearization] = []
    discs: list[Discretization] = []
    for i, u in enumerate(inputs):
        lin, disc, following = interval(model, sample_time, xs[i], u, integrator, rk4_steps)
        lins.append(lin)
        discs.append(disc)
        if i + 1 < len(inputs):
            xs.append(following)
    points = OperatingPoints(x=np.array(xs), u=np.array(inputs, dtype=float), warm=warm)
    return points, tuple(lins), tuple(discs)


def linearize_intervals(model: NumericModel, sample_time: float, points: OperatingPoints,
                        integrator: Integrator = "exact", rk4_steps: int = 1
                        ) -> tuple[tuple[Linearization, ...], tuple[Discretization, ...]]:
    """Linearize and discretize every interval at given operating points (stage 2 alone)."""
    done = [interval(model, sample_time, x, u, integrator, rk4_steps)
            for x, u in zip(points.x, points.u)]
    return tuple(d[0] for d in done), tuple(d[1] for d in done)


def predict_ltv(layout: QpLayout, lins: tuple[Linearization, ...],
                discs: tuple[Discretization, ...], x0: Array, u_prev: Array) -> LtvPrediction:
    """The time-varying step-response recursion (module docstring, 3).

    ``row`` is block row ``i`` of ``Gamma`` (``d x_{k+i} / d du_l``, ``l < i``); block row
    ``i+1`` is ``A_d,i row + B_d,i`` on ``l < i`` and ``B_d,i`` at ``l = i``.
    """
    n, nx, nu = layout.horizon, layout.nx, layout.nu
    ny, ng = layout.ny, layout.ng
    gamma = np.zeros((n, n, nx, nu))
    x_free = np.zeros((n, nx))
    y_blocks = np.zeros((n, n, ny, nu))
    y_free = np.zeros((n, ny))
    g_blocks = np.zeros((n, n, ng, nu))
    g_free = np.zeros((n, ng))
    state = np.array(x0, dtype=float)
    row = np.zeros((n, nx, nu))
    for i in range(n):
        d, lin = discs[i], lins[i]
        # step k+i -> k+i+1 over interval i
        state = d.A_d @ state + d.B_d @ u_prev + d.K_d
        row[:i] = np.einsum("ab,lbm->lam", d.A_d, row[:i]) + d.B_d
        row[i] = d.B_d
        gamma[i], x_free[i] = row, state
        # outputs and constraint functions at k+i+1, linearized with interval i's point
        y_blocks[i, : i + 1] = np.einsum("ob,lbm->lom", lin.C_c, row[: i + 1]) + lin.D_c
        y_free[i] = lin.C_c @ state + lin.D_c @ u_prev + lin.y_c
        g_blocks[i, : i + 1] = np.einsum("cb,lbm->lcm", lin.G_c, row[: i + 1]) + lin.H_c
        g_free[i] = lin.G_c @ state + lin.H_c @ u_prev + lin.g_c
    return LtvPrediction(gamma=gamma, x_free=x_free, y_blocks=y_blocks, y_free=y_free,
                         g_blocks=g_blocks, g_free=g_free)


def condense_ltv(layout: QpLayout, pred: LtvPrediction, preview: Array,
                 u_prev: Array, terminal: tuple[Array, Array] | None = None) -> CondensedQP:
    """The QP of :func:`slmpcgen.formulations.condensed.condense` from the block prediction,
    summing over
    the non-zero blocks only (module docstring, 4)."""
    n, nu, ng = layout.horizon, layout.nu, layout.ng
    qw = output_weight_diagonal(layout).reshape(n, layout.ny)  # per step: terminal on the last
    rw = np.diag(np.asarray(layout.input_rate_weights, dtype=float))
    preview = np.asarray(preview, dtype=float).reshape(n, layout.nr)
    err = pred.y_free - preview[:, :layout.ny]
    Y = pred.y_blocks
    P = np.zeros((n * nu, n * nu))
    q = np.zeros(n * nu)
    for m in range(n):
        cm = slice(m * nu, (m + 1) * nu)
        # P_(l,m), l <= m: steps i = m+1..N (index m..N-1), where Y_{i,m} and Y_{i,l} are set
        blocks = np.einsum("ilop,io,ioc->lpc", Y[m:, : m + 1], qw[m:], Y[m:, m])
        for l in range(m):
            cl = slice(l * nu, (l + 1) * nu)
            P[cl, cm] = blocks[l]
            P[cm, cl] = blocks[l].T
        P[cm, cm] = 0.5 * (blocks[m] + blocks[m].T) + rw
        q[cm] = np.einsum("iop,io,io->p", Y[m:, m], qw[m:], err[m:])
    P, q = add_input_cost(layout, P, q, preview, u_prev)
    if terminal is not None:  # x_N's sensitivities are the last block row of Gamma
        sens = pred.gamma[n - 1].transpose(1, 0, 2).reshape(layout.nx, n * nu)
        p_add, q_add = condensed_terms(terminal, sens, pred.x_free[n - 1], u_prev)
        P, q = P + p_add, q + q_add

    a_g = pred.g_blocks.transpose(0, 2, 1, 3).reshape(n * ng, n * nu)
    g_low = np.tile(layout.g_lower, n) - pred.g_free.reshape(-1)
    g_up = np.tile(layout.g_upper, n) - pred.g_free.reshape(-1)
    bounded = list(layout.bounded_inputs)
    nb = len(bounded)
    a_u = np.zeros((n * nb, n * nu))
    for i in range(n):
        for b, inp in enumerate(bounded):
            a_u[i * nb + b, inp : (i + 1) * nu : nu] = 1.0  # u_{k+i} - u_prev = sum_{l<=i} du_l
    u_low = np.tile(np.asarray(layout.u_lower)[bounded] - u_prev[bounded], n)
    u_up = np.tile(np.asarray(layout.u_upper)[bounded] - u_prev[bounded], n)
    qp = CondensedQP(P=P, q=q, A=np.vstack([a_g, a_u]), l=np.concatenate([g_low, u_low]),
                     u=np.concatenate([g_up, u_up]))
    return scale_condensed(layout, soften(layout, qp) if layout.n_soft else qp)


def plan_from(du: Array, u_prev: Array, u_lower: Array, u_upper: Array, x: Array,
              first: Discretization) -> Plan:
    """The inputs of a solution (:func:`planned_inputs`), and the state they predict at the
    next sample from ``x`` by interval 0's discretization ``first``."""
    inputs = planned_inputs(du, u_prev, u_lower, u_upper)
    return Plan(u=inputs, x_next=first.A_d @ x + first.B_d @ inputs[0] + first.K_d)


def planned_inputs(du: Array, u_prev: Array, u_lower: Array, u_upper: Array) -> Array:
    """The inputs of a solution's increments, ``u_{k+i} = clip(u_prev + du_0 + ... + du_i)``
    (``N x n_u``; the clipping removes only the solver's tolerance-sized violations)."""
    steps = np.asarray(du, dtype=float).reshape(-1, len(u_prev))
    return np.asarray(np.clip(u_prev + np.cumsum(steps, axis=0), u_lower, u_upper), dtype=float)


def build_ltv_qp(layout: QpLayout, model: NumericModel, x: Array, u_prev: Array,
                 preview: Array, plan: Plan | None
                 ) -> tuple[OperatingPoints, tuple[Linearization, ...],
                            tuple[Discretization, ...], LtvPrediction, CondensedQP]:
    """Stages 1-4 at the measured state ``x``: along ``plan`` shifted, from its predicted
    state, or at the held input ``u_prev`` from ``x`` without one (cold start)."""
    if plan is None:
        inputs = np.tile(np.asarray(u_prev, dtype=float), (layout.horizon, 1))
        return build_ltv_qp_at(layout, model, x, u_prev, preview, inputs, False)
    return build_ltv_qp_at(layout, model, x, u_prev, preview, shift_inputs(plan), True,
                           start=plan.x_next)


def build_ltv_qp_at(layout: QpLayout, model: NumericModel, x: Array, u_prev: Array,
                    preview: Array, inputs: Array, warm: bool, start: Array | None = None
                    ) -> tuple[OperatingPoints, tuple[Linearization, ...],
                               tuple[Discretization, ...], LtvPrediction, CondensedQP]:
    """Stages 1-4 at the measured state ``x``, the intervals linearized at ``inputs`` from the
    operating state ``start`` (default ``x``)."""
    points, lins, discs = rollout_intervals(
        model, layout.sample_time, x if start is None else np.asarray(start, dtype=float),
        inputs, warm, layout.integrator, layout.rk4_steps)
    pred = predict_ltv(layout, lins, discs, x, u_prev)
    # the terminal term about the plan's last operating point, with its interval's linearization
    terminal = terminal_at(layout, lins[-1], discs[-1], preview,
                           np.concatenate([points.x[-1], points.u[-1]]))
    return points, lins, discs, pred, condense_ltv(layout, pred, preview, u_prev, terminal)


class AlongPlanQp(Protocol):
    """One formulation's stages 1-5 along a plan: the QP of the time-varying model, solved (the
    condensed one here; the stage-wise one in :mod:`slmpcgen.formulations.sparse`). It keeps
    only its solver's warm start. ``plan`` None is the cold start; ``shift`` says whether the
    plan is the previous step's (shifted by a sample, from the state it predicted) or one of
    this step (mode sqp's later iterations: as it is, from the measurement)."""

    def reset(self, u_prev: Array) -> None:
        """Forget the solver's warm start."""

    def build(self, x: Array, u_prev: Array, preview: Array, plan: Plan | None, shift: bool
              ) -> tuple[Linearization, Discretization, Prediction | None,
                         CondensedQP | StageQP]:
        """Stages 1-4 as :meth:`LtvReferenceController.build_qp` returns them."""

    def attempt(self, x: Array, u_prev: Array, preview: Array, plan: Plan | None,
                shift: bool) -> LtvStepResult:
        """Stages 1-5 at the measured state ``x``; the plan of a usable solution."""


def operating_inputs(layout: QpLayout, u_prev: Array, plan: Plan | None, shift: bool = True
                     ) -> tuple[Array, bool, Array | None]:
    """A step's operating inputs, whether they are a plan's, and the operating state to start
    from: the held input from the measurement (None) without a plan; along the previous step's
    plan shifted, from its predicted state; along a plan of this step as it is, from the
    measurement."""
    if plan is None:
        return np.tile(np.asarray(u_prev, dtype=float), (layout.horizon, 1)), False, None
    if shift:
        return shift_inputs(plan), True, plan.x_next
    return plan.u, True, None


class CondensedAlongPlan:
    """The condensed LTV QP, solved by the SLMPC reference's own OSQP code path (same pattern,
    set-up, warm start and fallback), so both references solve identical QPs identically."""

    def __init__(self, spec: ModelSpec, model: NumericModel, layout: QpLayout,
                 solver: SolverSettings | None = None) -> None:
        self.model, self.layout = model, layout
        self._qp_solver = ReferenceController(spec, solver=solver, model=model)

    def reset(self, u_prev: Array) -> None:
        self._qp_solver.reset(u_prev)

    def build(self, x: Array, u_prev: Array, preview: Array, plan: Plan | None, shift: bool
              ) -> tuple[Linearization, Discretization, Prediction | None,
                         CondensedQP | StageQP]:
        inputs, warm, start = operating_inputs(self.layout, u_prev, plan, shift)
        _, lins, discs, pred, qp = build_ltv_qp_at(self.layout, self.model, x, u_prev,
                                                   preview, inputs, warm, start)
        return lins[0], discs[0], pred.dense(), qp

    def attempt(self, x: Array, u_prev: Array, preview: Array, plan: Plan | None,
                shift: bool) -> LtvStepResult:
        layout = self.layout
        inputs, warm, start = operating_inputs(layout, u_prev, plan, shift)
        try:
            points, lins, discs, pred, qp = build_ltv_qp_at(layout, self.model, x, u_prev,
                                                            preview, inputs, warm, start)
        except np.linalg.LinAlgError:
            raise SimulationError("the mass matrix is singular at an operating point of the "
                                  "horizon") from None
        check_qp_finite(qp, "(the model is undefined at an operating point of the horizon)")
        begin = time.perf_counter()
        du, status, iterations = self._qp_solver.solve_qp(qp)
        du = physical_increments(layout, du)  # mpc.scaling: the QP's du_hat
        elapsed = time.perf_counter() - begin
        u = np.clip(u_prev + du[: layout.nu], layout.u_lower, layout.u_upper)
        plan_next = plan_from(du[: layout.n_du], u_prev, np.asarray(layout.u_lower),
                              np.asarray(layout.u_upper), x, discs[0]) \
            if status in USABLE else None
        return LtvStepResult(points, lins, discs, pred, qp, du, status, iterations, u.copy(),
                             plan_next, elapsed)


class LtvReferenceController:
    """Stateful LTV reference controller: the last input, the plan and the solver's warm start.

    Parameters
    ----------
    spec
        The validated model.
    model
        Its numeric model; built from ``spec`` when omitted.
    solver
        OSQP settings of the condensed QP; default: the spec's ``solver`` section.
    along
        The formulation's QP along the plan: built for ``spec`` from :func:`make_along` when
        omitted (the condensed one).
    """

    def __init__(self, spec: ModelSpec, model: NumericModel | None = None,
                 solver: SolverSettings | None = None,
                 along: Callable[[ModelSpec, NumericModel, QpLayout], AlongPlanQp] | None = None
                 ) -> None:
        self.spec = spec
        self.model = model if model is not None else NumericModel(build_symbolic(spec))
        self.layout = make_layout(spec, self.model)
        self.along: AlongPlanQp = (
            CondensedAlongPlan(spec, self.model, self.layout, solver) if along is None
            else along(spec, self.model, self.layout))
        self.u_lower = np.asarray(self.layout.u_lower)
        self.u_upper = np.asarray(self.layout.u_upper)
        self.u_prev = np.zeros(spec.nu)
        self.plan: Plan | None = None

    def reset(self, u_prev: Array) -> None:
        """Forget the plan and the warm start and set the previously applied input."""
        self.along.reset(u_prev)
        self.u_prev = np.array(u_prev, dtype=float)
        self.plan = None

    def build_qp(self, x: Array, preview: Array
                 ) -> tuple[Linearization, Discretization, Prediction | None,
                            CondensedQP | StageQP]:
        """Stages 1-4 at ``x`` along the stored plan (none after :meth:`reset`: the cold
        start), shaped as :meth:`ReferenceController.build_qp`'s: the first interval's
        linearization and discretization, the prediction stacked (None for the stage-wise
        QP), the QP (for validate)."""
        return self.along.build(np.asarray(x, float), self.u_prev, np.asarray(preview, float),
                                self.plan, True)

    def step(self, x: Array, preview: Array) -> LtvStepResult:
        """One control step: ``preview`` holds the references at ``k+1..k+N`` (N x n_y).

        Along a plan, a step that fails (an error at an operating point, or a QP without a
        usable solution) is tried once more cold, from ``x`` at the held input, as the
        generated C's feedback does (module docstring, 5)."""
        return self._retrying(x, preview, self._attempt)

    def _retrying(self, x: Array, preview: Array,
                  attempt: Callable[[Array, Array, Plan | None], Outcome]) -> Outcome:
        """``attempt`` along the plan, and once more cold when that fails; then keep its
        input and plan."""
        x = np.asarray(x, dtype=float)
        preview = np.asarray(preview, dtype=float)
        check_step_inputs(self.layout, x, preview)
        result = None
        if self.plan is not None:
            try:
                result = attempt(x, preview, self.plan)
            except SimulationError:
                result = None
        if result is None or result.plan is None:  # no plan: its solution was not usable
            result = attempt(x, preview, None)
        self.u_prev, self.plan = result.u.copy(), result.plan
        return result

    def _attempt(self, x: Array, preview: Array, plan: Plan | None) -> LtvStepResult:
        """Stages 1-5 along ``plan`` (None: cold), without changing the controller's state."""
        return self.along.attempt(x, self.u_prev, preview, plan, True)
