"""Solver backend "ipm": the sparse formulation's stage-wise QP by a primal-dual
interior-point method whose Newton systems are solved by a Riccati recursion over the stages.

Its C is ``ipm_solver.c.j2``; its numpy twin, operation for operation, is
:mod:`slmpcgen.backends.ipm`. It serves the sparse formulation only (:attr:`serves`): the QP it
reads is the stage data ``<p>_condense.c`` of ``sparse.c.j2`` leaves in the workspace.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from slmpcgen.backends.base import (
    BackendBuild,
    ConstraintAccess,
    NoCondensedSolver,
    OutputFile,
    ReferenceSolution,
    SolverBackend,
)
from slmpcgen.backends.ipm import (
    CORRECT_BELOW,
    CORRECT_BY,
    CORRECT_GAIN,
    CORRECT_HIGH,
    CORRECT_LOW,
    CORRECTORS,
    COSTATE_ROUNDING,
    EQ_DELTA,
    FAST,
    GAMMA,
    MAX_ITER,
    MU_START,
    T_START,
    TAU,
    WARM_LAMBDA,
    WARM_SCALE,
    IpmSettings,
    solve_stage_qp,
)
from slmpcgen.codegen.creal import Real, literal
from slmpcgen.codegen.workspace import Member, ints, reals
from slmpcgen.formulations.layout import QpLayout
from slmpcgen.formulations.stages import StageQP
from slmpcgen.model.spec import ModelSpec
from slmpcgen.model.symbolic import SymbolicModel

#: The stopping tolerance (relative to the QP's scale, see ipm_solver.c.j2) per precision:
#: 1e-10 in double (6 digits above rounding at the data's scale); 1e-5 in float (about 80 times
#: float's epsilon: below it the Newton steps are rounding).
TOLERANCE: dict[Real, float] = {"double": 1.0e-10, "float": 1.0e-5}
#: The residuals' rounding floor per unit of the largest costate, per precision
#: (:data:`COSTATE_ROUNDING` times the unit roundoff).
COSTATE_TOLERANCE: dict[Real, float] = {
    "double": COSTATE_ROUNDING * float(np.finfo(np.float64).eps),
    "float": COSTATE_ROUNDING * float(np.finfo(np.float32).eps)}
#: Gondzio's centrality correctors per iteration per precision: :data:`CORRECTORS` in double
#: (see there); two in float, where four (more solves on one factorization, each step nearer
#: the boundary) made the float32 cart-pole's C end one of validate's six box points (seed 0)
#: in err_solver that two solve, and the QPs of the closed loops in double are what four were
#: measured to help.
CORRECTORS_OF: dict[Real, int] = {"double": CORRECTORS, "float": 2}
#: The C status a twin's outcome implies.
C_STATUS = {"solved": "solved", "inaccurate": "warn_not_solved", "not_solved": "err_solver",
            "failed": "err_solver"}


def ipm_settings(real: Real) -> IpmSettings:
    """The twin's settings for a build in ``real``."""
    return IpmSettings(max_iter=MAX_ITER, tol=TOLERANCE[real],
                       costate_tol=COSTATE_TOLERANCE[real], correctors=CORRECTORS_OF[real])


@dataclass(frozen=True)
class StageTwin(NoCondensedSolver):
    """The numpy twin as ``validate``'s reference solver (cold-started, as the C: validate
    resets it before each point)."""

    settings: IpmSettings

    def solve_stage(self, qp: StageQP) -> ReferenceSolution:
        twin = solve_stage_qp(qp, self.settings)
        return ReferenceSolution(f"the numpy twin: {twin.status}", C_STATUS[twin.status],
                                 twin.iterations, np.asarray(twin.v).reshape(-1))



@dataclass(frozen=True)
class RiccatiIpmBackend(SolverBackend):
    """The ``ipm`` backend (see the module docstring)."""

    def members(self, prefix: str, layout: QpLayout) -> tuple[Member, ...]:
        n, nz, nu = layout.horizon, layout.stage_size, layout.stage_inputs  # <P>_SZ, <P>_SV
        m = max(layout.stage_rows, 1)  # <P>_IPM_M: one masked row at least
        rows = n * m
        soft = [("vs", n * nu, "ipm: the iterate's v = [du; e] (e_0: the slacks)")] \
            if layout.n_soft else []
        equalities = [("ye", rows, "ipm: the equality rows' multipliers"),
                      ("dye", rows, "ipm: step in ye")] if layout.equalities else []
        return reals(prefix, [
            *soft,
            ("z", n * nz, "ipm: stages z_1..z_N"),
            ("pi", n * nz, "ipm: costates"),
            ("tl", rows, "ipm: lower slacks"), ("th", rows, "ipm: upper slacks"),
            ("ll", rows, "ipm: lower multipliers"), ("lh", rows, "ipm: upper multipliers"),
            *equalities,
            ("sl", rows, "ipm: lam_lo / t_lo"), ("sh", rows, "ipm: lam_hi / t_hi"),
            ("rl", rows, "ipm: lower slack residuals"), ("rh", rows, "ipm: upper slack residuals"),
            ("gz", n * nz, "ipm: stationarity in z"), ("gv", n * nu, "ipm: stationarity in v"),
            ("gzd", n * nz, "ipm: a step's gradient"),
            ("rcl", rows, "ipm: complementarity right-hand sides"), ("rch", rows, "ipm: ditto"),
            ("dv", n * nu, "ipm: step in v"), ("dzs", n * nz, "ipm: step in z"),
            ("dpi", n * nz, "ipm: step in pi"),
            ("dtl", rows, "ipm: step in t_lo"), ("dth", rows, "ipm: step in t_hi"),
            ("dll", rows, "ipm: step in lam_lo"), ("dlh", rows, "ipm: step in lam_hi"),
            ("atl", rows, "ipm: predictor (then corrector candidate) step in t_lo"),
            ("ath", rows, "ipm: ditto t_hi"),
            ("all", rows, "ipm: predictor (then corrector candidate) step in lam_lo"),
            ("alh", rows, "ipm: ditto lam_hi"),
            ("ccl", rows, "ipm: a centrality corrector's right-hand sides"),
            ("cch", rows, "ipm: ditto"),
            ("cv", n * nu, "ipm: its step in v"), ("czs", n * nz, "ipm: its step in z"),
            ("cpi", n * nz, "ipm: its step in pi"),
            ("ricc_p", n * nz * nz, "ipm: Riccati P_1..P_N"),
            ("ricc_l", n * nu * nu, "ipm: Cholesky factors of R + Bz' P Bz"),
            ("ricc_se", n * nu * nz, "ipm: Bz' P Az"),
            ("ricc_gain", n * nu * nz, "ipm: the gains K = -(R + Bz' P Bz)^-1 Bz' P Az"),
            ("ricc_pv", n * nz, "ipm: Riccati vectors p_1..p_N"),
            ("ricc_k", n * nu, "ipm: feed-forward terms"),
            ("tmp_pb", nz * nu, "ipm: P Bz"),
            ("tmp_closed", nz * nz, "ipm: Az + Bz K"), ("tmp_t", nz * nz, "ipm: P (Az + Bz K)"),
            ("ipm_scale", 1, "ipm: the last QP's scale (with the warm start: it needs a "
             "similar one)"),
        ]) + ints([("ipm_warm", 1, "ipm: 1 when the next solve may start from the last one's "
                    "solution (set only by a build with the warm start: mode slmpc, "
                    "solver.warm_start)")])

    def context(self, build: BackendBuild) -> Mapping[str, object]:
        real = build.real
        return {"tau": literal(TAU, real), "fast": literal(FAST, real),
                "gamma": literal(GAMMA, real),
                "tol": literal(TOLERANCE[real], real),
                "costate_tol": literal(COSTATE_TOLERANCE[real], real),
                "t_start": literal(T_START, real),
                "mu_start": literal(MU_START, real), "ipm_max_iter": MAX_ITER,
                "correctors": CORRECTORS_OF[real], "correct_below": literal(CORRECT_BELOW, real),
                "correct_by": literal(CORRECT_BY, real),
                "correct_low": literal(CORRECT_LOW, real),
                "correct_high": literal(CORRECT_HIGH, real),
                "correct_gain": literal(CORRECT_GAIN, real),
                "eq_delta": literal(EQ_DELTA, real),
                "warm_lambda": literal(WARM_LAMBDA, real),
                "warm_scale": literal(WARM_SCALE, real),
                "ipm_warm": build.spec.mpc.mode == "slmpc" and build.spec.solver.warm_start,
                "ipm_v": "vs" if build.layout.n_soft else "du",
                "ipm_equalities": build.layout.equalities}

    def reference_solver(self, spec: ModelSpec, model: SymbolicModel,
                         layout: QpLayout) -> StageTwin:
        return StageTwin(ipm_settings(spec.codegen.real))

    def stage_reference_solver(self, spec: ModelSpec, model: SymbolicModel,
                               layout: QpLayout) -> StageTwin:
        return StageTwin(ipm_settings(spec.codegen.real))


IPM = RiccatiIpmBackend(
    name="ipm",
    summary="a primal-dual interior-point method (Mehrotra) whose Newton systems are solved by "
            "a Riccati recursion over the stages",
    files=(OutputFile("ipm_solver.c.j2", "{p}_solver.c", source=True),),
    instances="Every workspace is a controller of its own: a program may hold several.",
    status_comment="the interior-point method's status of the last solve (0 solved, "
                   "1 inaccurate, 2 not solved, 3 a factorization broke down)",
    iterations_comment="interior-point iterations of the last solve",
    constraint_access=ConstraintAccess.STAGEWISE,
    header_template="ipm_api.h.j2",
    serves="sparse",
    stage_states="z",
)
