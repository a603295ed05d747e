"""Solver backend "osqp" on the sparse formulation: OSQP's generated embedded solver (mode 2)
on the stage-wise QP, stacked.

Variables ``w = [v_0 .. v_{N-1}, z_1 .. z_N]`` and rows ``[dynamics; stage rows]`` as
:func:`slmpcgen.formulations.sparse.stacked_rows` defines them: the one-step dynamics
``z_{i+1} - Az z_i - Bz v_i = bz`` as equality rows (``l = u``; the first also carries
``Az z_0``), then the rows ``D z_i`` of each stage. The cost is block diagonal: ``R`` on each
``v_i`` (diagonal) and ``Q_i`` on each ``z_i`` (full upper triangle).

The structure is the *structural* pattern, every entry explicit (see the project's notes on
OSQP code generation and :mod:`slmpcgen.backends.osqp`): ``A_d``, ``B_d`` and the constraint
rows ``[G_c, H_c]`` taken as dense, the identity blocks of ``Az``, ``Bz`` and of the step to
``z_{i+1}`` and the input-bound selections (``1``, or the input's scale with ``mpc.scaling``).
In mode slmpc ``A_d``, ``B_d``, ``G_c``, ``H_c`` change every step: the C sends all of ``P``
and ``A`` (CSC values in the structural order) through ``osqp_update_data_mat`` and ``q``,
``l``, ``u`` through ``osqp_update_data_vec``, then warm-starts from the previous solution
(``osqp_warm_start``, which rescales it by the new equilibration). Not shifted one stage:
measured on the VSA's 16 s replay in C, the shifted start kept 25 iterations for 600 steps
and then took 1000-2600 a step, the unshifted one 25 throughout (OSQP's own iterates, left
in the previous step's scaling: 1.6x the median time). All of ``A``, although its constants
do not change: with OSQP's scaling an update unscales and rescales the whole matrix, so entries
not sent drift by rounding (measured with OSQP's Python solver on the VSA replay's first 1000
QPs, only the changing entries sent: from step ~500 on 75-390 iterations a step, block
medians, where the full update keeps 25), and the matrix work is the whole matrix either way.

Soft constraints are the stage-wise QP's (the slacks as stage states, ``e_0`` setting them:
:mod:`slmpcgen.formulations.sparse`), and along the plan (modes ltv, sqp) every stage's data
are its interval's; the pattern is the same either way, built from one stage's block masks
(:class:`StageStructure`), which the C reads too.

Its numpy reference is OSQP's Python solver on the same stacked QP with the same settings and
the same warm start (:class:`OsqpStageSolver`); ``validate`` compares the C with
:class:`StageMirror`, the Python solver set up exactly as the generated one.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import osqp

from slmpcgen.arrays import Array, Mask
from slmpcgen.backends.base import (
    BackendBuild,
    ConstraintAccess,
    NoCondensedSolver,
    OutputFile,
    ReferenceSolution,
    SolverBackend,
    VendorSource,
)
from slmpcgen.backends.osqp import (
    OSQP_ERRORS,
    OSQP_HEADERS,
    OSQP_INCLUDES,
    SolverGenerationError,
    c_status,
    clash_reason,
    name_clash,
    osqp_sources,
    static_bytes,
    write_codegen,
)
from slmpcgen.codegen.creal import Real
from slmpcgen.codegen.workspace import Member, ints, reals
from slmpcgen.errors import SimulationError
from slmpcgen.formulations.condensed import (
    DATA_INVALID,
    OSQP_INFTY,
    USABLE,
    csc_pattern,
    csc_values,
    osqp_refuses,
    steady_preview,
)
from slmpcgen.formulations.layout import QpLayout
from slmpcgen.formulations.sparse import stacked_size, stage_qp
from slmpcgen.formulations.stages import StageQP, StageSolution
from slmpcgen.model.numeric import NumericModel, initial_conditions
from slmpcgen.model.spec import ModelSpec, SolverSettings
from slmpcgen.model.symbolic import SymbolicModel


@dataclass(frozen=True)
class StageStructure:
    """The stacked QP's sizes and structural patterns for one layout (see the module
    docstring). The patterns are built from the structural masks of one stage's blocks
    (:attr:`az_mask`, :attr:`bz_mask`, :attr:`bz0_mask`, :attr:`d_mask`), which the C also
    reads (``<p>_osqp_*_mask``): both visit the same entries in the same order."""

    horizon: int
    nx: int
    nu: int
    #: Rows of one stage (NG, then the bounded inputs, then the soft upper sides and s >= 0).
    m: int
    ng: int
    bounded: tuple[int, ...]
    #: The soft constraints (their rows ``g`` among the NG): the stage's slack states.
    soft: tuple[int, ...] = ()

    @property
    def ns(self) -> int:
        return len(self.soft)

    @property
    def nz(self) -> int:
        """The stage ``z_i = [x; u; s]``."""
        return self.nx + self.nu + self.ns

    @property
    def nv(self) -> int:
        """The stage input ``v_i = [du_i; e_i]``."""
        return self.nu + self.ns

    @property
    def n_var(self) -> int:
        return stacked_size(self.horizon, self.nz, self.nv, self.m)[0]

    @property
    def n_con(self) -> int:
        return stacked_size(self.horizon, self.nz, self.nv, self.m)[1]

    @property
    def p_nnz(self) -> int:
        """Structural entries of P (without forming the pattern: the spec's size bound asks
        before anything is allocated)."""
        return self.horizon * (self.nv + self.nz * (self.nz + 1) // 2)

    @property
    def a_nnz(self) -> int:
        """Structural entries of A: ``Bz0`` in ``v_0``'s columns and ``Bz`` in the other
        ``v_i``'s; the identity of the step to ``z_i``, ``Az`` (but in the last stage) and the
        stage's rows ``D`` in each ``z_i``'s (counted from the masks' sizes, see
        :attr:`a_pattern`)."""
        n, nx, nu, nz, ns = self.horizon, self.nx, self.nu, self.nz, self.ns
        bz = (nx + 1) * nu
        az = nx * (nx + nu) + nu + ns
        d = self.ng * (nx + nu) + len(self.bounded) + 3 * ns + ns * (nx + nu)
        return bz * n + ns + n * nz + (n - 1) * az + n * d

    @cached_property
    def bz_mask(self) -> Mask:
        """``Bz = [B_d, 0; I, 0; 0, 0]`` of the stages ``i >= 1`` (their ``e_i`` enter nothing)."""
        mask = np.zeros((self.nz, self.nv), dtype=bool)
        mask[:self.nx, :self.nu] = True
        mask[range(self.nx, self.nx + self.nu), range(self.nu)] = True
        return mask

    @cached_property
    def bz0_mask(self) -> Mask:
        """Stage 0's ``Bz0``: ``Bz`` and ``e_0`` setting the slacks ``s_1``."""
        mask = self.bz_mask.copy()
        mask[range(self.nx + self.nu, self.nz), range(self.nu, self.nv)] = True
        return mask

    @cached_property
    def az_mask(self) -> Mask:
        """``Az = [A_d, B_d, 0; 0, I, 0; 0, 0, I]``."""
        mask = np.zeros((self.nz, self.nz), dtype=bool)
        mask[:self.nx, :self.nx + self.nu] = True
        mask[range(self.nx, self.nz), range(self.nx, self.nz)] = True
        return mask

    @cached_property
    def d_mask(self) -> Mask:
        """One stage's rows: ``[G_c, H_c]`` (a soft constraint's with ``+1`` on its slack), the
        bounded inputs' selections, the soft upper sides (the constraint's ``[G_c, H_c]`` and
        ``-1`` on its slack) and ``s >= 0``."""
        nx, nu, ng, ns = self.nx, self.nu, self.ng, self.ns
        mask = np.zeros((max(self.m, 1), self.nz), dtype=bool)[:self.m]
        mask[:ng, :nx + nu] = True
        for k, inp in enumerate(self.bounded):
            mask[ng + k, nx + inp] = True
        upper = ng + len(self.bounded)
        for k, c in enumerate(self.soft):
            mask[c, nx + nu + k] = True
            mask[upper + k, :nx + nu] = True
            mask[upper + k, nx + nu + k] = True
            mask[upper + ns + k, nx + nu + k] = True
        return mask

    def v(self, i: int) -> int:
        """The first column of ``v_i`` (``i = 0..N-1``)."""
        return i * self.nv

    def z(self, i: int) -> int:
        """The first column of ``z_i`` (``i = 1..N``)."""
        return self.horizon * self.nv + (i - 1) * self.nz

    def stage_row(self, i: int) -> int:
        """The first row of stage ``i``'s rows (``i = 1..N``)."""
        return self.horizon * self.nz + (i - 1) * self.m

    @cached_property
    def p_pattern(self) -> Mask:
        """Upper triangle: ``R`` (diagonal) on each ``v_i``, ``Q_i`` (full) on each ``z_i``."""
        mask = np.zeros((self.n_var, self.n_var), dtype=bool)
        for i in range(self.horizon):
            c = self.v(i)
            mask[range(c, c + self.nv), range(c, c + self.nv)] = True
        for i in range(1, self.horizon + 1):
            c = self.z(i)
            mask[c:c + self.nz, c:c + self.nz] = np.triu(np.ones((self.nz, self.nz), bool))
        return mask

    @cached_property
    def a_pattern(self) -> Mask:
        """``A``'s structural pattern (rows: dynamics, then stage rows)."""
        n, nz, nv = self.horizon, self.nz, self.nv
        pattern = np.zeros((self.n_con, self.n_var), dtype=bool)
        for i in range(n):  # v_i enters the dynamics row block i through -Bz
            pattern[i * nz:(i + 1) * nz, self.v(i):self.v(i) + nv] = \
                self.bz0_mask if i == 0 else self.bz_mask
        for i in range(1, n + 1):
            c = self.z(i)
            # +I: z_i is the left-hand side of the dynamics row block i - 1
            pattern[range((i - 1) * nz, i * nz), range(c, c + nz)] = True
            if i < n:  # -Az in row block i
                pattern[i * nz:(i + 1) * nz, c:c + nz] = self.az_mask
            r = self.stage_row(i)
            pattern[r:r + self.m, c:c + nz] = self.d_mask
        return pattern


def _mask_literal(mask: Mask) -> str:
    """A structural mask as a C initializer, row-major."""
    return ", ".join("1" if v else "0" for v in np.asarray(mask).reshape(-1))


def structure(layout: QpLayout) -> StageStructure:
    """The stacked QP's structure of ``layout``."""
    return StageStructure(layout.horizon, layout.nx, layout.nu, layout.stage_rows, layout.ng,
                          tuple(layout.bounded_inputs), tuple(layout.soft))


@dataclass(frozen=True)
class StackedData:
    """One stage-wise QP as OSQP's data: CSC values of ``P`` (upper) and ``A`` in the
    structural pattern, ``q``, and the bounds clamped to +-OSQP_INFTY."""

    px: Array
    q: Array
    ax: Array
    low: Array
    up: Array


def stacked_data(shape: StageStructure, qp: StageQP) -> StackedData:
    """:class:`StackedData` of ``qp``, computed as the C computes it (``Az z_0 + bz`` summed
    left to right, so both give OSQP the same bits)."""
    n, nv, nz, m = shape.horizon, shape.nv, shape.nz, shape.m
    P = np.zeros((shape.n_var, shape.n_var))
    A = np.zeros((shape.n_con, shape.n_var))
    q = np.zeros(shape.n_var)
    low = np.zeros(shape.n_con)
    up = np.zeros(shape.n_con)
    for i in range(n):
        c = shape.v(i)
        P[c:c + nv, c:c + nv] = qp.R[i]
        A[i * nz:(i + 1) * nz, c:c + nv] = -qp.B[i]
    for i in range(1, n + 1):
        c = shape.z(i)
        P[c:c + nz, c:c + nz] = qp.Q[i]
        q[c:c + nz] = qp.q[i]
        A[(i - 1) * nz:i * nz, c:c + nz] = np.eye(nz)
        if i < n:
            A[i * nz:(i + 1) * nz, c:c + nz] = -qp.A[i]
        r = shape.stage_row(i)
        A[r:r + m, c:c + nz] = qp.D[i]
        low[r:r + m], up[r:r + m] = qp.lo[i], qp.hi[i]
    for row in range(nz):
        first = 0.0
        for j in range(nz):
            first += float(qp.A[0][row, j]) * float(qp.z0[j])
        low[row] = up[row] = first + float(qp.b[0][row])
    for i in range(1, n):
        low[i * nz:(i + 1) * nz] = up[i * nz:(i + 1) * nz] = qp.b[i]
    return StackedData(px=csc_values(P, shape.p_pattern), q=q,
                       ax=csc_values(A, shape.a_pattern),
                       low=np.maximum(low, -OSQP_INFTY), up=np.minimum(up, OSQP_INFTY))


def _setup(solver: osqp.OSQP, shape: StageStructure, data: StackedData,
           settings: SolverSettings) -> None:
    solver.setup(csc_pattern(shape.p_pattern, data.px), data.q,
                 csc_pattern(shape.a_pattern, data.ax), data.low, data.up,
                 eps_abs=settings.eps_abs, eps_rel=settings.eps_rel,
                 max_iter=settings.max_iter, warm_starting=True, polishing=False,
                 verbose=False)


def seed_stage_qp(spec: ModelSpec, layout: QpLayout, model: NumericModel) -> StageQP:
    """The stage-wise QP the generated solver is set up with: at the simulation initial
    condition, the outputs there as the reference (only its structure and scaling matter)."""
    x0, u0 = initial_conditions(spec)
    where = (f"{spec.file}: simulation: the osqp backend is set up with the QP at the initial "
             "state and input")
    try:
        with np.errstate(all="ignore"):
            from slmpcgen.formulations.condensed import discretize, linearize

            lin = linearize(model, x0, u0)
            disc = discretize(lin, layout.sample_time)
            qp = stage_qp(layout, lin, disc, x0, u0, steady_preview(layout, model, x0, u0))
    except (np.linalg.LinAlgError, ArithmeticError, ValueError):
        raise SolverGenerationError(f"{where}, and the model is not defined there") from None
    for name in ("A", "B", "b", "Q", "q", "R", "D"):
        if not np.all(np.isfinite(getattr(qp, name))):
            raise SolverGenerationError(f"{where}; the QP array {name} is not finite there "
                                        "(choose another initial_state)")
    return qp


def seeded_stage_solver(spec: ModelSpec, model: SymbolicModel,
                        layout: QpLayout) -> osqp.OSQP:
    """An OSQP Python solver set up exactly as the generated one (same structure, data and
    settings)."""
    shape = structure(layout)
    data = stacked_data(shape, seed_stage_qp(spec, layout, NumericModel(model)))
    solver = osqp.OSQP()
    try:
        _setup(solver, shape, data, spec.solver)
    except OSQP_ERRORS as exc:
        raise SolverGenerationError(f"{spec.file}: OSQP refused the stage-wise QP at the "
                                    f"initial state (setup error {exc}): check the model's "
                                    "scaling and simulation.initial_state") from None
    return solver


def _increments(shape: StageStructure, x: Array) -> Array:
    """The stage inputs ``v`` (N, nv) of a stacked solution (``v_i = [du_i; e_i]``)."""
    return np.asarray(x[:shape.horizon * shape.nv], dtype=float).reshape(shape.horizon,
                                                                          shape.nv)


class OsqpStageSolver:
    """The numpy reference's solver: OSQP's Python solver on the stacked QP with the model
    file's settings, set up at the first QP (as the condensed reference), then updated and
    warm-started from the previous solution, as the generated C."""

    def __init__(self, shape: StageStructure, settings: SolverSettings) -> None:
        self.shape = shape
        self.settings = settings
        self._solver: osqp.OSQP | None = None
        self._warm: tuple[Array, Array] | None = None

    def reset(self) -> None:
        self._solver = None
        self._warm = None

    def solve(self, qp: StageQP) -> StageSolution:
        shape = self.shape
        data = stacked_data(shape, qp)
        zeros = np.zeros((shape.horizon, shape.nv))
        if osqp_refuses(data.q, data.low, data.up, data.px, data.ax):  # the C's ERR_SOLVER
            self._warm = None
            return StageSolution(zeros, DATA_INVALID, 0, False)
        if self._solver is None:
            self._solver = osqp.OSQP()
            try:
                _setup(self._solver, shape, data, self.settings)
            except OSQP_ERRORS as exc:
                raise SimulationError(f"OSQP refused the stage-wise QP ({exc})") from None
        else:  # the C's order: vectors, matrices, then the warm start in the new scaling
            self._solver.update(q=data.q, l=data.low, u=data.up, Px=data.px, Ax=data.ax)
            x0, y0 = self._warm if self._warm is not None else (
                np.zeros(shape.n_var), np.zeros(shape.n_con))
            self._solver.warm_start(x=x0, y=y0)
        result = self._solver.solve(raise_error=False)
        status = str(result.info.status)
        x, y = result.x, result.y
        usable = (status in USABLE and x is not None and y is not None
                  and bool(np.all(np.isfinite(x))) and bool(np.all(np.isfinite(y))))
        if not usable:
            self._warm = None
            return StageSolution(zeros, status, int(result.info.iter), False)
        self._warm = (np.array(x, dtype=float), np.array(y, dtype=float))
        stages = np.vstack([qp.z0, np.asarray(x[shape.horizon * shape.nv:], dtype=float)
                            .reshape(shape.horizon, shape.nz)])
        return StageSolution(_increments(shape, np.asarray(x)), status, int(result.info.iter),
                             True, stages)


class StageMirror:
    """``validate``'s reference: an OSQP Python solver set up exactly as one compiled
    library's C solver (:func:`seeded_stage_solver`); each QP is solved from zero iterates,
    as the C after a reset (both keep the step size rho they adapted)."""

    def __init__(self, spec: ModelSpec, model: SymbolicModel, layout: QpLayout) -> None:
        self.shape = structure(layout)
        self.solver = seeded_stage_solver(spec, model, layout)

    def solve_stage(self, qp: StageQP) -> ReferenceSolution:
        shape = self.shape
        data = stacked_data(shape, qp)
        if osqp_refuses(data.q, data.low, data.up, data.px, data.ax):
            return ReferenceSolution(f"OSQP: {DATA_INVALID}", "err_solver", 0, None)
        self.solver.warm_start(x=np.zeros(shape.n_var), y=np.zeros(shape.n_con))
        self.solver.update(q=data.q, l=data.low, u=data.up, Px=data.px, Ax=data.ax)
        solution = self.solver.solve(raise_error=False)
        status = str(solution.info.status)
        du = None if solution.x is None else _increments(shape, solution.x).reshape(-1)
        return ReferenceSolution(f"OSQP: {status}", c_status(status), int(solution.info.iter),
                                 du)


@dataclass(frozen=True)
class OsqpSparseBackend(SolverBackend):
    """The ``osqp`` backend of the sparse formulation (see the module docstring)."""

    def members(self, prefix: str, layout: QpLayout) -> tuple[Member, ...]:
        shape = structure(layout)
        return reals(prefix, [
            ("P_x", shape.p_nnz, "osqp: the stacked Hessian's CSC values (upper triangle)"),
            ("A_x", shape.a_nnz, "osqp: the stacked constraint matrix's CSC values"),
            ("q", shape.n_var, "osqp: the stacked gradient"),
            ("l", shape.n_con, "osqp: the stacked lower bounds"),
            ("u", shape.n_con, "osqp: the stacked upper bounds"),
            ("zs", shape.horizon * shape.nz, "osqp: the last solution's stages z_1..z_N"),
        ]) + ints([("warm", 1, "osqp: 1 when OSQP's last solution is a warm start")])

    def context(self, build: BackendBuild) -> Mapping[str, object]:
        shape = structure(build.layout)
        return {"osqp_n": shape.n_var, "osqp_m": shape.n_con,
                "osqp_p_nnz": shape.p_nnz, "osqp_a_nnz": shape.a_nnz,
                "osqp_stage_m": shape.m,
                "osqp_bz_mask": _mask_literal(shape.bz_mask),
                "osqp_bz0_mask": _mask_literal(shape.bz0_mask),
                "osqp_az_mask": _mask_literal(shape.az_mask),
                "osqp_d_mask": _mask_literal(shape.d_mask) if shape.m else "0"}

    def reference_solver(self, spec: ModelSpec, model: SymbolicModel,
                         layout: QpLayout) -> NoCondensedSolver:
        return NoCondensedSolver()

    def stage_reference_solver(self, spec: ModelSpec, model: SymbolicModel,
                               layout: QpLayout) -> StageMirror:
        return StageMirror(spec, model, layout)

    def stage_solver(self, spec: ModelSpec, layout: QpLayout) -> OsqpStageSolver:
        return OsqpStageSolver(structure(layout), spec.solver)

    def refuse(self, spec: ModelSpec, layout: QpLayout) -> tuple[str, str] | None:
        symbol = name_clash(spec.name)
        if symbol is not None:
            return ("name", clash_reason(spec.name, symbol))
        return None

    def vendor_sources(self, real: Real) -> tuple[VendorSource, ...]:
        return tuple(VendorSource(path, flags) for path, flags in osqp_sources(real))

    def write_vendor(self, build: BackendBuild, stage: Path) -> tuple[tuple[Path, ...], int]:
        shape = structure(build.layout)
        solver = seeded_stage_solver(build.spec, build.model, build.layout)
        if (int(shape.p_pattern.sum()), int(shape.a_pattern.sum())) != (shape.p_nnz,
                                                                         shape.a_nnz):
            raise SolverGenerationError("the stacked QP's patterns disagree with their counts")
        return write_codegen(solver, build.spec.name, stage / "osqp", build.real,
                             shape.p_nnz, shape.a_nnz)

    def solver_bytes(self, folder: Path, prefix: str, real: Real) -> int:
        return static_bytes(folder / "osqp" / f"{prefix}_osqp_workspace.c", real)


OSQP_SPARSE = OsqpSparseBackend(
    name="osqp",
    summary="OSQP's generated embedded solver (ADMM on the stacked stage-wise QP, "
            "warm-started)",
    files=(OutputFile("osqp_sparse_solver.c.j2", "{p}_solver.c", source=True),),
    instances="The OSQP solver is one static object: one {p} controller per program.",
    status_comment="OSQP's status value of the last solve (1 = solved)",
    iterations_comment="ADMM iterations of the last solve",
    constraint_access=ConstraintAccess.STAGEWISE,
    header_template="osqp_sparse_api.h.j2",
    vendor="OSQP",
    include_dirs=OSQP_INCLUDES,
    headers=OSQP_HEADERS,
    exact_iterations=True,
    float_may_stop_early=True,
    serves="sparse",
    stage_states="zs",
)
