"""The reference solver the solver stage gives the C's own QP: the backend's own
(:meth:`~slmpcgen.backends.base.SolverBackend.reference_solver`: for ``osqp`` the mirror, an
OSQP Python solver set up like the generated one and following it; for ``active_set`` the
numpy twin), one per compiled library; in a float build the active-set twin in double, for the
exact solution of the C's float QP (:func:`~slmpcgen.tools.validate.checks.check_solver` says
why these solvers)."""

from __future__ import annotations

from slmpcgen.backends.active_set import TwinSolver
from slmpcgen.backends.base import ReferenceSolution, ReferenceSolver, StageReferenceSolver
from slmpcgen.backends.registry import backend_for
from slmpcgen.formulations.stages import CondensedQP
from slmpcgen.tools.validate.subject import Subject

#: One reference solver per compiled library: a C solver with state (OSQP's) is one static
#: object per loaded library, whatever the number of GeneratedController objects wrapping it.
_REFERENCES: dict[str, ReferenceSolver | None] = {}
_STAGE_REFERENCES: dict[str, StageReferenceSolver | None] = {}


def reference_solver(subject: Subject) -> ReferenceSolver | None:
    """The backend's reference solver that follows the C solver of ``subject``'s library
    (``None``: the backend has none, and the solver stage is skipped)."""
    key = subject.c.c.module_name
    if key not in _REFERENCES:
        _REFERENCES[key] = backend_for(subject.c.backend, "condensed").reference_solver(
            subject.spec, subject.model.model, subject.layout)
    return _REFERENCES[key]


def stage_reference_solver(subject: Subject) -> StageReferenceSolver | None:
    """The sparse backend's reference solver for ``subject``'s library (one per library, as
    :func:`reference_solver`; ``None``: the backend has none)."""
    key = subject.c.c.module_name
    if key not in _STAGE_REFERENCES:
        _STAGE_REFERENCES[key] = backend_for(subject.c.backend, "sparse") \
            .stage_reference_solver(subject.spec, subject.model.model, subject.layout)
    return _STAGE_REFERENCES[key]


def float_solve(subject: Subject, qp: CondensedQP) -> ReferenceSolution:
    """A float build: the QP the float C solves, read back (float values are exact in
    double), solved exactly by the numpy active-set twin in double, from a cold start; the C's
    float solution must be within float rounding of it
    (:data:`~slmpcgen.tools.validate.tolerance.TOLERANCES_FLOAT`)."""
    found = TwinSolver(subject.spec.solver.max_iter).solve(qp)
    return ReferenceSolution(found.said + " in double", found.status, found.iterations,
                             found.du)
