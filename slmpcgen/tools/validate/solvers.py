"""The reference solver of each backend, which the solver stage gives the C's own QP: one running
the generated solver's algorithm (for ``osqp`` the mirror, an OSQP Python solver set up like the
generated one and following it; for ``active_set`` the numpy twin; in a float build the twin in
double, for the exact solution of the C's float QP), returning its status, the C status it
implies, its iterations and its solution (:func:`~slmpcgen.tools.validate.checks.check_solver`
says why these solvers)."""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
import osqp

from slmpcgen.backends.osqp import seeded_solver
from slmpcgen.backends.qp_dense import QpStatus, solve_qp_dual
from slmpcgen.formulations.condensed import OSQP_INFTY, CondensedQP, csc_values
from slmpcgen.formulations.layout import Array
from slmpcgen.tools.validate.subject import Subject

#: One mirror per compiled library: its C solver is one static object per loaded library,
#: whatever the number of GeneratedController objects wrapping it.
_MIRRORS: dict[str, osqp.OSQP] = {}


def mirror(subject: Subject) -> osqp.OSQP:
    """The Python OSQP that follows the C solver of ``subject``'s library (see
    :func:`~slmpcgen.tools.validate.checks.check_solver`)."""
    key = subject.c.c.module_name
    solver = _MIRRORS.get(key)
    if solver is None:
        solver = _MIRRORS[key] = seeded_solver(subject.spec, subject.model.model, subject.layout)
    return solver


def c_status(osqp_status: str) -> str:
    """The C step's status for an OSQP status (what the generated ``<name>_solve`` returns)."""
    if osqp_status == "solved":
        return "solved"
    if osqp_status in ("solved inaccurate", "maximum iterations reached"):
        return "warn_not_solved"
    return "err_solver"


def _osqp_solve(subject: Subject, qp: CondensedQP) -> tuple[str, str, int, Array | None]:
    """The mirror on ``qp``: OSQP's status, the C status it implies, iterations, solution."""
    layout = subject.layout
    solver = mirror(subject)
    solver.warm_start(x=np.zeros(layout.n_var), y=np.zeros(layout.n_con))
    solver.update(q=qp.q, l=np.maximum(qp.l, -OSQP_INFTY), u=np.minimum(qp.u, OSQP_INFTY),
                  Px=csc_values(qp.P, subject.p_mask), Ax=csc_values(qp.A, subject.a_mask))
    solution = solver.solve(raise_error=False)
    status = str(solution.info.status)
    x = None if solution.x is None else np.asarray(solution.x, dtype=float)
    return f"OSQP: {status}", c_status(status), int(solution.info.iter), x


def _active_set_solve(subject: Subject, qp: CondensedQP) -> tuple[str, str, int, Array | None]:
    """The numpy twin of the active-set solver on ``qp``, from a cold start (as after init)."""
    twin = solve_qp_dual(qp.P, qp.q, qp.A, qp.l, qp.u, max_iter=subject.spec.solver.max_iter)
    wanted = {QpStatus.OK: "solved", QpStatus.MAX_ITER: "warn_not_solved"}.get(twin.status,
                                                                              "err_solver")
    return f"the numpy twin: {twin.status.name.lower()}", wanted, twin.iterations, twin.x


def _float_solve(subject: Subject, qp: CondensedQP) -> tuple[str, str, int, Array | None]:
    """A float build: the QP the float C solves, read back (float values are exact in
    double), solved exactly by the numpy twin in double, from a cold start; the C's float
    solution must be within float rounding of it
    (:data:`~slmpcgen.tools.validate.tolerance.TOLERANCES_FLOAT`)."""
    said, wanted, iterations, x = _active_set_solve(subject, qp)
    return said + " in double", wanted, iterations, x


#: The reference solver of each backend the solver stage knows.
SOLVER_REFERENCES: Mapping[str, Callable[[Subject, CondensedQP],
                                         tuple[str, str, int, Array | None]]] = {
    "osqp": _osqp_solve,
    "active_set": _active_set_solve,
}
