"""Validate a generated controller against the numpy reference, stage by stage.

This package holds the one implementation of every check: ``slmpcgen validate``, the pytest
plugin (:mod:`slmpcgen.pytest_plugin`) and slmpcgen's own test suite all call it. The generated
folder is compiled through :class:`~slmpcgen.native.loader.GeneratedController` and each stage of
the C is compared with the reference (:mod:`slmpcgen.formulations.condensed`) at seeded points:

============== ======================================================= =========
stage          compared                                                tolerance
============== ======================================================= =========
dynamics       ``xdot = F(x, u)``                                      1e-12
linearization  ``xdot, A_c, B_c, K_c, C_c, D_c, y_c, G_c, H_c, g_c``   1e-12
discretization ``A_d, B_d, K_d``                                       1e-11
qp             ``P, q, A, l, u`` (infinite bounds as +-1e30)           1e-10
solver         the C step's status, iterations and first input ``u_k`` 1e-6
============== ======================================================= =========

The solver stage gives the C's own QP, at points whose QP HiGHS certifies feasible, to a solver
running the generated one's algorithm; the qp stage ties that QP to the reference's, with the
C's own constraint matrix, never one rebuilt here. A check passes, fails, or is skipped (nothing
to compare it with: a backend without a reference solver). A skipped check has not passed: the
report then ends ``NOT VALIDATED`` and ``slmpcgen validate`` exits 1, as on a failure; it exits
0 only when every check ran and passed.

The submodules, each importing only those listed before it:

:mod:`~slmpcgen.tools.validate.tolerance`
    each stage's default tolerance and its reason (double and float builds), ``--tol`` parsing;
:mod:`~slmpcgen.tools.validate.points`
    the seeded points (``box`` and ``near``), pulling one towards the initial condition, the
    feasibility margin of its QP;
:mod:`~slmpcgen.tools.validate.subject`
    the compiled controller with its reference and model; whether a folder is a model's build;
:mod:`~slmpcgen.tools.validate.solvers`
    the reference solver of each backend, for the solver stage;
:mod:`~slmpcgen.tools.validate.checks`
    the stage checks and their measure of error;
:mod:`~slmpcgen.tools.validate.report`
    ``slmpcgen validate``: every check into a report, its exit decision and its text.
"""

from slmpcgen.model.spec import load_spec
from slmpcgen.tools.validate.checks import (
    SAME_ALGORITHM_FAILS,
    TOO_FEW_FEASIBLE,
    StageCheck,
    _c_qp,
    check_discretization,
    check_dynamics,
    check_linearization,
    check_qp,
    check_solver,
    run_all,
    run_check,
)
from slmpcgen.tools.validate.points import (
    POINT_CLASSES,
    Point,
    feasibility_margin,
    model_box,
    sample_points,
)
from slmpcgen.tools.validate.report import Report, format_report, validate_model
from slmpcgen.tools.validate.subject import Subject, folder_mismatch
from slmpcgen.tools.validate.tolerance import (
    STAGES,
    TOLERANCES,
    TOLERANCES_FLOAT,
    ValidationUsageError,
    parse_tolerances,
    tolerances,
)

# The names other code imports from here (load_spec and _c_qp only for
# tests/test_validate_checks.py, which calls them as validate.load_spec and validate._c_qp).
__all__ = [
    "POINT_CLASSES",
    "SAME_ALGORITHM_FAILS",
    "STAGES",
    "TOLERANCES",
    "TOLERANCES_FLOAT",
    "TOO_FEW_FEASIBLE",
    "Point",
    "Report",
    "StageCheck",
    "Subject",
    "ValidationUsageError",
    "_c_qp",
    "check_discretization",
    "check_dynamics",
    "check_linearization",
    "check_qp",
    "check_solver",
    "feasibility_margin",
    "folder_mismatch",
    "format_report",
    "load_spec",
    "model_box",
    "parse_tolerances",
    "run_all",
    "run_check",
    "sample_points",
    "tolerances",
    "validate_model",
]
