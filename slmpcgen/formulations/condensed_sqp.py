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

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.formulations.condensed_ltv import (
    AlongPlanQp,
    LtvReferenceController,
    LtvStepResult,
    Plan,
    operating_inputs,
)
from slmpcgen.formulations.layout import QpLayout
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
    """Stateful SQP reference: the LTV reference's plan and QP (``along``), iterated per
    step."""

    def __init__(self, spec: ModelSpec, model: NumericModel | None = None,
                 solver: SolverSettings | None = None,
                 along: Callable[[ModelSpec, NumericModel, QpLayout], AlongPlanQp] | None = None
                 ) -> None:
        super().__init__(spec, model=model, solver=solver, along=along)
        self.max_iterations = spec.mpc.sqp_iterations
        self.tolerance = spec.mpc.sqp_tolerance

    def step(self, x: Array, preview: Array) -> SqpStepResult:  # type: ignore[override]
        """One SQP step; failing at iteration 0 along a plan, it is tried once more cold (the
        LTV reference's rule)."""
        return self._retrying(x, preview, self._iterate)

    def _iterate(self, x: Array, preview: Array, previous: Plan | None) -> SqpStepResult:
        """The iterations along the ``previous`` step's plan (None: cold), without changing the
        controller's state."""
        # iteration 0 along the previous step's plan shifted, then along the last iterate's
        current, shift = previous, True
        results: list[LtvStepResult] = []
        changes: list[float] = []
        plan: Plan | None = None
        status, u = "", np.clip(self.u_prev, self.u_lower, self.u_upper)
        elapsed = 0.0
        for _ in range(self.max_iterations):
            inputs = operating_inputs(self.layout, self.u_prev, current, shift)[0]
            result = self.along.attempt(x, self.u_prev, preview, current, shift)
            elapsed += result.solve_seconds
            if result.plan is None:  # its solution is not used
                if not results:  # the LTV mode's failure: hold the input, no plan
                    status = result.status
                    results.append(result)
                break  # a later failure keeps the previous iteration's plan and input
            plan, u, status = result.plan, result.u, result.status
            results.append(result)
            changes.append(plan_change(plan.u, inputs))
            current, shift = plan, False
            if changes[-1] <= self.tolerance:
                break
        return SqpStepResult(tuple(results), tuple(changes), status, u.copy(), plan, elapsed)
