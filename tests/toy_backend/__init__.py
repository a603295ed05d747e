"""A solver backend that lives in the tests only: the proof that the backend interface is closed.

``TOY`` solves the condensed QP without rows, ``du = -P^-1 q``, in C (its template in this
folder) and in numpy (its reference solver). Registering it (:func:`slmpcgen.backends.registry
.register`) makes ``solver.backend: toy`` a valid model file; nothing of the package changes.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slmpcgen.backends.base import (
    BackendBuild,
    ConstraintAccess,
    OutputFile,
    ReferenceSolution,
    SolverBackend,
)
from slmpcgen.codegen.workspace import Member, reals
from slmpcgen.formulations.layout import QpLayout
from slmpcgen.formulations.stages import CondensedQP
from slmpcgen.model.spec import ModelSpec
from slmpcgen.model.symbolic import SymbolicModel


class UnconstrainedSolver:
    """The numpy reference: the same minimum by numpy's Cholesky (no state)."""

    def solve(self, qp: CondensedQP) -> ReferenceSolution:
        try:
            factor = np.linalg.cholesky(qp.P)
        except np.linalg.LinAlgError:
            return ReferenceSolution("numpy: P is not positive definite", "err_solver", 0, None)
        du = -np.linalg.solve(factor.T, np.linalg.solve(factor, qp.q))
        return ReferenceSolution("numpy: -P^-1 q", "solved", 0, du)

    def follow(self, qp: CondensedQP) -> None:
        """No state to follow."""


@dataclass(frozen=True)
class ToyBackend(SolverBackend):
    """Unconstrained QPs only: a model with input bounds or constraints is refused."""

    def members(self, prefix: str, layout: QpLayout) -> tuple[Member, ...]:
        n = layout.n_var
        return reals(prefix, [("P_x", n * (n + 1) // 2, "QP Hessian, packed upper triangle"),
                              ("toy_l", n * n, "toy: its Cholesky factor, row-major")])

    def context(self, build: BackendBuild) -> Mapping[str, object]:
        return {}

    def reference_solver(self, spec: ModelSpec, model: SymbolicModel,
                         layout: QpLayout) -> UnconstrainedSolver:
        return UnconstrainedSolver()

    def refuse(self, spec: ModelSpec, layout: QpLayout) -> tuple[str, str] | None:
        if layout.n_con:
            return ("solver.backend", "the toy backend solves QPs without rows: remove "
                    "input_bounds and constraints")
        return None


TOY = ToyBackend(
    name="toy",
    summary="a test's Cholesky solve of the unconstrained QP",
    files=(OutputFile("toy_solver.c.j2", "{p}_solver.c", source=True),),
    instances="Every workspace is a controller of its own.",
    status_comment="0 = solved, -1 = P not positive definite",
    iterations_comment="always 0 (a direct solve)",
    constraint_access=ConstraintAccess.NONE,
    template_folder=Path(__file__).resolve().parent,
)
