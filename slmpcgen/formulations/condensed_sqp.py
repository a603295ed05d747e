"""The numpy reference of mode sqp: the LTV mode's QP, iterated (Gauss-Newton SQP).

Mode ltv (:mod:`slmpcgen.formulations.condensed_ltv`) linearizes the horizon once per step, along
the shifted previous plan, and applies the QP's solution. Mode sqp repeats that at the same
measured state: iteration ``j`` linearizes and discretizes every interval along the plan
iteration ``j - 1`` returned (iteration 0 along the shifted previous plan, exactly the LTV
step), condenses, solves, and takes the solution's inputs as the new plan, with the full step
(no line search: each QP is the Gauss-Newton model of the horizon problem at the current plan,
and its solution is the new iterate). It stops after ``mpc.sqp_iterations`` iterations, or
earlier when the plan moved by at most ``mpc.sqp_tolerance``: the largest change of a planned
input, ``|u_new - u_old| / (1 + |u_old|)``. A zero change is the Gauss-Newton KKT condition:
the plan is then a stationary point of the horizon problem whose dynamics are the intervals'
steps of the LTV mode (``mpc.integrator``: the exponential Rosenbrock-Euler step, each
interval's exact discretization of its own linearization, local error ``O(T_s^3)``; or the RK4
map, whose sensitivities are its exact derivatives), so at convergence this is the NMPC's
solution to that integrator's accuracy: with RK4 at the NMPC baseline's 20 steps per sample,
its solution (``tests/test_sqp.py``: within 3e-9 A of IPOPT's on VSA).

Iteration 0 starts from the previous plan's predicted state (the real-time-iteration split of
:mod:`slmpcgen.formulations.condensed_ltv`, what the C's ``<name>_prepare`` computes); the later
ones linearize along the new plan from the measured state, in the feedback.

A failed QP at iteration 0 is the LTV mode's failure (the held input, no plan); at a later
iteration the previous iteration's plan is kept and its first input applied (the status is
that iteration's), since it is a solution of a QP of this step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.errors import SimulationError
from slmpcgen.formulations.condensed import USABLE, check_qp_finite
from slmpcgen.formulations.condensed_ltv import (
    LtvReferenceController,
    LtvStepResult,
    Plan,
    build_ltv_qp_at,
    plan_from,
    shift_inputs,
)
from slmpcgen.formulations.scaling import physical_increments
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec, SolverSettings


def plan_change(new: Array, old: Array) -> float:
    """The SQP stopping measure: ``max |new - old| / (1 + |old|)`` over the planned inputs."""
    return float(np.max(np.abs(new - old) / (1.0 + np.abs(old))))


@dataclass(frozen=True)
class SqpStepResult:
    """One SQP step: every iteration's LTV result (the last one's input is applied)."""

    iterates: tuple[LtvStepResult, ...]  # one per SQP iteration run
    changes: tuple[float, ...]  # plan_change of each iteration's solution
    status: str
    u: Array
    plan: Plan | None
    solve_seconds: float = field(compare=False)

    @property
    def du(self) -> Array:
        return self.iterates[-1].du

    @property
    def qp(self) -> object:
        return self.iterates[-1].qp

    @property
    def iterations(self) -> int:
        """The QP solver's iterations, summed over the SQP iterations."""
        return sum(r.iterations for r in self.iterates)

    @property
    def sqp_iterations(self) -> int:
        return len(self.changes)


class SqpReferenceController(LtvReferenceController):
    """Stateful SQP reference: the LTV reference's plan and OSQP, iterated per step."""

    def __init__(self, spec: ModelSpec, model: NumericModel | None = None,
                 solver: SolverSettings | None = None) -> None:
        super().__init__(spec, model=model, solver=solver)
        self.max_iterations = spec.mpc.sqp_iterations
        self.tolerance = spec.mpc.sqp_tolerance

    def step(self, x: Array, preview: Array) -> SqpStepResult:  # type: ignore[override]
        """One SQP step; failing at iteration 0 along a plan, it is tried once more cold (the
        LTV reference's rule)."""
        return self._retrying(x, preview, self._iterate)

    def _iterate(self, x: Array, preview: Array, previous: Plan | None) -> SqpStepResult:
        """The iterations along the ``previous`` step's plan (None: cold), without changing the
        controller's state."""
        layout, n = self.layout, self.layout.horizon
        origin: Array | None = None  # iteration 0 from the plan's predicted state, then x
        if previous is None:
            inputs, warm = np.tile(self.u_prev, (n, 1)), False
        else:
            inputs, warm, origin = shift_inputs(previous), True, previous.x_next
        results: list[LtvStepResult] = []
        changes: list[float] = []
        plan: Plan | None = None
        status, u = "", np.clip(self.u_prev, self.u_lower, self.u_upper)
        elapsed = 0.0
        for _ in range(self.max_iterations):
            try:
                points, lins, discs, pred, qp = build_ltv_qp_at(
                    layout, self.model, x, self.u_prev, preview, inputs, warm, origin)
            except np.linalg.LinAlgError:
                raise SimulationError("the mass matrix is singular at an operating point of "
                                      "the horizon") from None
            check_qp_finite(qp, "(the model is undefined at an operating point of the "
                            "horizon)")
            start = time.perf_counter()
            du, solved, iterations = self._qp_solver.solve_qp(qp)
            elapsed += time.perf_counter() - start
            du = physical_increments(layout, du)
            if solved not in USABLE:
                if not results:  # the LTV mode's failure: hold the input, no plan
                    status = solved
                    results.append(LtvStepResult(points, lins, discs, pred, qp, du, solved,
                                                 iterations, u.copy(), None, elapsed))
                break  # a later failure keeps the previous iteration's plan and input
            plan = plan_from(du[: layout.n_du], self.u_prev, self.u_lower, self.u_upper, x,
                             discs[0])
            u = np.clip(self.u_prev + du[: layout.nu], self.u_lower, self.u_upper)
            status = solved
            results.append(LtvStepResult(points, lins, discs, pred, qp, du, solved, iterations,
                                         u.copy(), plan, elapsed))
            changes.append(plan_change(plan.u, inputs))
            inputs, warm, origin = plan.u, True, None
            if changes[-1] <= self.tolerance:
                break
        return SqpStepResult(tuple(results), tuple(changes), status, u.copy(), plan, elapsed)
