"""Solver backend "active_set": the condensed QP by the dense dual active-set method of
Goldfarb and Idnani, hot-started from the previous step's active set.

Its C is ``active_set_solver.c.j2`` (the constraint matrix as an operator over the
formulation's blocks, never stored) and the solver proper ``qp_dense.{h,c}.j2``, whose numpy
twin, step for step, is :mod:`slmpcgen.backends.qp_dense`; the twin is also the reference
solver ``slmpcgen validate`` compares the C with.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from slmpcgen.backends.base import (
    BackendBuild,
    ConstraintAccess,
    OutputFile,
    ReferenceSolution,
    SolverBackend,
)
from slmpcgen.backends.qp_dense import QpStatus, solve_qp_dual
from slmpcgen.codegen.creal import INFINITY, Real, literal, suffix
from slmpcgen.codegen.templates import check_prefix_and_real, check_size, render
from slmpcgen.codegen.workspace import Member, ints, reals
from slmpcgen.formulations.layout import QpLayout
from slmpcgen.formulations.stages import CondensedQP
from slmpcgen.model.spec import ModelSpec
from slmpcgen.model.symbolic import SymbolicModel

#: The C templates and the file each one becomes (``{prefix}`` substituted).
QP_DENSE_FILES: Mapping[str, str] = {
    "qp_dense.h.j2": "{prefix}_qp_dense.h",
    "qp_dense.c.j2": "{prefix}_qp_dense.c",
}

#: The C status a twin's outcome implies.
_STATUS = {QpStatus.OK: "solved", QpStatus.MAX_ITER: "warn_not_solved"}


@dataclass(frozen=True)
class TwinSolver:
    """The numpy twin of the C solver, cold-started on every QP (as after ``<p>_init``: the
    solver stage resets the C before each step it compares)."""

    max_iter: int

    def solve(self, qp: CondensedQP) -> ReferenceSolution:
        twin = solve_qp_dual(qp.P, qp.q, qp.A, qp.l, qp.u, max_iter=self.max_iter)
        return ReferenceSolution(f"the numpy twin: {twin.status.name.lower()}",
                                 _STATUS.get(twin.status, "err_solver"), twin.iterations, twin.x)

    def follow(self, qp: CondensedQP) -> None:
        """Cold-started: nothing to follow."""


def qp_work_bytes(n: int, m: int, real_bytes: int) -> int:
    """sizeof of the active-set solver's work struct (see qp_dense.h), padding included."""
    reals_count = n * (n + 1) // 2 + 6 * n + 2 * max(m, 1)
    size = reals_count * real_bytes + (2 * n + 1) * 4 + max(m, 1)
    return -(-size // real_bytes) * real_bytes


def qp_dense_context(prefix: str, real: Real, max_n: int,
                     max_m: int) -> dict[str, object]:
    """The context of the ``qp_dense`` templates.

    Parameters
    ----------
    prefix
        Lowercase C prefix of every emitted symbol (``vsa`` gives ``vsa_qp_solve``).
    real
        The floating type of the generated code.
    max_n, max_m
        Largest number of variables (>= 1) and of rows (>= 0): they size the work struct.

    Returns
    -------
    dict
        ``prefix``, ``PREFIX``, ``real``, ``max_n``, ``max_m`` and the file names ``header``
        and ``source``.
    """
    check_prefix_and_real(prefix, real)
    check_size("max_n", max_n, 1)
    check_size("max_m", max_m, 0)
    return {
        "prefix": prefix,
        "PREFIX": prefix.upper(),
        "real": real,
        "f": suffix(real),
        "infty": literal(INFINITY[real], real),
        "max_n": max_n,
        # A zero-length array is not C99: size the row arrays for at least one row.
        "max_m": max(max_m, 1),
        "header": QP_DENSE_FILES["qp_dense.h.j2"].format(prefix=prefix),
        "source": QP_DENSE_FILES["qp_dense.c.j2"].format(prefix=prefix),
    }


def render_qp_dense(prefix: str, real: Real, max_n: int,
                    max_m: int) -> dict[str, str]:
    """The solver's C files as ``{file name: text}`` (arguments: :func:`qp_dense_context`)."""
    context = qp_dense_context(prefix, real, max_n, max_m)
    return {out.format(prefix=prefix): render(template, context)
            for template, out in QP_DENSE_FILES.items()}


@dataclass(frozen=True)
class ActiveSetBackend(SolverBackend):
    """The ``active_set`` backend (see the module docstring)."""

    def members(self, prefix: str, layout: QpLayout) -> tuple[Member, ...]:
        return reals(prefix, [("P_x", layout.n_var**2, "QP Hessian: packed upper triangle "
                               "from the condensing, then the solver's n x n array")]) + ints([
            ("active", layout.n_var, "warm start: the previous active set"),
            ("n_active", 1, "its size"),
            ("factor_status", 1, "the Cholesky factorization's status (solver_prepare)")])

    def context(self, build: BackendBuild) -> Mapping[str, object]:
        layout = build.layout
        return qp_dense_context(build.spec.name, build.real, layout.n_var, layout.n_con)

    def reference_solver(self, spec: ModelSpec, model: SymbolicModel,
                         layout: QpLayout) -> TwinSolver:
        return TwinSolver(spec.solver.max_iter)

    def refuse(self, spec: ModelSpec, layout: QpLayout) -> tuple[str, str] | None:
        for c in spec.constraints:
            if c.soft is not None and c.soft.quadratic == 0.0:
                return (f"constraints.{c.name}.soft.quadratic",
                        "0 (a pure L1 penalty) needs the osqp backend: the active-set solver "
                        "needs a positive definite Hessian, and a slack without a quadratic "
                        "weight has none; write a small weight (1e-6 keeps the penalty exact "
                        "where the hard QP is feasible) or solver.backend: osqp")
        return None

    def includes(self, prefix: str) -> tuple[str, ...]:
        return (f"{prefix}_qp_dense.h",)

    def opaque_fields(self, prefix: str) -> tuple[tuple[str, str, str], ...]:
        return ((f"{prefix}_qp_work", "qp", "the active-set solver's work"),)

    def work_bytes(self, layout: QpLayout, real: Real) -> int:
        return qp_work_bytes(layout.n_var, layout.n_con, 8 if real == "double" else 4)


ACTIVE_SET = ActiveSetBackend(
    name="active_set",
    summary="the dense dual active-set method of Goldfarb and Idnani, hot-started from the "
            "previous step's active set",
    files=(OutputFile("active_set_solver.c.j2", "{p}_solver.c", source=True),
           *(OutputFile(t, o.replace("{prefix}", "{p}"), source=o.endswith(".c"))
             for t, o in QP_DENSE_FILES.items())),
    instances="Every workspace is a controller of its own: a program may hold several.",
    status_comment="the active-set solver's status of the last solve (0 = solved)",
    iterations_comment="active-set iterations (additions and drops) of the last solve",
    constraint_access=ConstraintAccess.OPERATOR,
    header_template="active_set_api.h.j2",
    prepares=True,
)
