"""A generated C folder -> a Python object: compile it with cffi and wrap every stage in numpy.

The declarations come from the generated header itself (the lines between its
``slmpcgen:api-begin`` and ``slmpcgen:api-end`` markers are plain cffi ``cdef`` syntax), so the
Python side cannot drift from the C it loads. The object mirrors the reference stages and
returns the reference's dataclasses, so tests compare them field by field.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from slmpcgen.arrays import Array
from slmpcgen.backends.base import ConstraintAccess
from slmpcgen.backends.registry import backend_for
from slmpcgen.codegen.creal import INFINITY, Real
from slmpcgen.codegen.manifest import read_build
from slmpcgen.errors import BuildError
from slmpcgen.formulations.condensed_ltv import Plan
from slmpcgen.formulations.registry import named as named_formulation
from slmpcgen.formulations.stages import CondensedQP, Discretization, Linearization, StageQP
from slmpcgen.limits import MAX_GENERATED_FILE_BYTES
from slmpcgen.model.spec import Backend
from slmpcgen.model.yamlio import read_limited
from slmpcgen.native.cbuild import DEFAULT_COMPILE_ARGS, LoadedC, import_extension, load_c

_API = re.compile(r"/\* slmpcgen:api-begin[^\n]*\n(.*?)/\* slmpcgen:api-end \*/", re.S)


@dataclass(frozen=True)
class StepOutput:
    """What one C step returned."""

    u: Array
    status: str
    code: int
    iterations: int
    slack: Array  # the soft constraints' predicted largest violations (empty without any)


class GeneratedController:
    """The generated controller of one folder, loaded in this process.

    Parameters
    ----------
    folder
        A folder written by ``slmpcgen build`` (it holds ``<name>.h``).
    build_dir
        Where to compile (the extension's module name is unique per folder content).
    extension
        An extension already built from this folder (``c.path`` of a controller loaded
        elsewhere, its file copied here): imported instead of compiling.
    """

    def __init__(self, folder: Path, build_dir: Path, *, extension: Path | None = None) -> None:
        folder = Path(folder)
        built = read_build(folder)  # what the folder is: its manifest, never its C
        self.prefix = prefix = built.prefix
        header = folder / f"{prefix}.h"
        raw = read_limited(header, MAX_GENERATED_FILE_BYTES, "a file of a generated folder",
                           lambda reason: BuildError(f"{header}: {reason}"))
        match = _API.search(raw.decode("utf-8", errors="replace"))
        if match is None:
            raise BuildError(f"{header}: no slmpcgen:api-begin/api-end section")
        self.backend: Backend = built.backend
        #: How the C's constraint matrix is read back (the backend's, from the registry).
        self.constraint_access = backend_for(
            built.backend, named_formulation(built.formulation).kind).constraint_access
        found = built.source_paths()
        sources = [path for path, _ in found]
        quiet = {path: flags.split() for path, flags in found if flags}
        # Fields only C needs (the solver's work struct) are left to the compiler: "...;".
        cdef = re.sub(r"/\* slmpcgen:opaque-begin.*?slmpcgen:opaque-end \*/", "...;",
                      match.group(1), flags=re.S)
        self.c: LoadedC = import_extension(extension) if extension is not None else \
            load_c(cdef, sources, list(built.include_paths()), build_dir,
                   DEFAULT_COMPILE_ARGS, headers=[header.name], source_flags=quiet)
        lib = self.c.lib
        P = prefix.upper()
        self.nx, self.nu, self.ny, self.ng = (getattr(lib, f"{P}_{k}") for k in
                                              ("NX", "NU", "NY", "NG"))
        #: Columns of a row of r: the outputs, then the inputs when they are weighted.
        self.nr: int = getattr(lib, f"{P}_NR", self.ny)
        self.horizon = getattr(lib, f"{P}_N")
        #: Runtime parameters (<NAME>_NP, 0 without), and the values set_parameters was given
        #: (re-applied after every reset: <name>_init restores the model file's).
        self.np: int = getattr(lib, f"{P}_NP", 0)
        self._parameters: Any = None
        self.n_var, self.n_con = getattr(lib, f"{P}_NVAR"), getattr(lib, f"{P}_NCON")
        self.codes = {getattr(lib, f"{P}_{k}"): k.lower() for k in
                      ("OK", "ERR_NONFINITE", "ERR_SINGULAR_MASS", "ERR_DISCRETIZE",
                       "ERR_SOLVER", "WARN_NOT_SOLVED", "ERR_ARGUMENT") if hasattr(lib, f"{P}_{k}")}
        self.ws = self.c.ffi.new(f"{prefix}_workspace *")
        if getattr(lib, f"{P}_NP", 0):  # ws->p holds the model file's values from the start
            zeros = self.c.ffi.new(f"{prefix}_real[]", getattr(lib, f"{P}_NU"))
            getattr(lib, f"{prefix}_init")(self.ws, zeros)
        #: The generated floating type; every array crosses the boundary in it.
        self.real: Real = "float" if self.c.ffi.sizeof(f"{prefix}_real") == 4 else "double"
        self.dtype: type[np.floating[Any]] = np.float32 if self.real == "float" else np.float64
        self.bounded_index = [int(v) for v in getattr(lib, f"{prefix}_bounded_index")]
        self.n_soft = int(getattr(lib, f"{P}_NSOFT"))
        #: The formulation (its block numbering); mode "ltv": linearized along the plan.
        self.formulation = named_formulation(built.formulation)
        self.ltv = self.formulation.along_plan
        self.soft_g = [int(v) for v in getattr(lib, f"{prefix}_soft_g")] if self.n_soft else []

    def _fn(self, name: str) -> Any:
        return getattr(self.c.lib, f"{self.prefix}_{name}")

    # -- helpers ---------------------------------------------------------------------------------

    def _in(self, values: Any, n: int) -> Any:
        """A C array of ``n`` reals holding ``values`` (rounded to float in the float build),
        and those values as float64."""
        array = np.ascontiguousarray(values, dtype=self.dtype).reshape(-1)
        if array.size != n:
            raise ValueError(f"expected {n} values, got {array.size}")
        return self.c.ffi.from_buffer(f"{self.real}[]", array), array.astype(np.float64)

    def _out(self, n: int) -> tuple[Any, Any]:
        """A zeroed C output array of ``n`` reals and the numpy array behind it."""
        array = np.zeros(n, dtype=self.dtype)
        return self.c.ffi.from_buffer(f"{self.real}[]", array), array

    def _ws(self, name: str, n: int, shape: tuple[int, ...] | None = None) -> Array:
        size = np.dtype(self.dtype).itemsize
        buf = self.c.ffi.buffer(getattr(self.ws, name), n * size)
        out = np.frombuffer(buf, dtype=self.dtype).astype(np.float64)
        return out.reshape(shape) if shape is not None else out

    def _check(self, code: int, stage: str) -> None:
        if code < 0:
            raise RuntimeError(f"{self.prefix}_{stage} returned {self.codes.get(code, code)}")

    # -- the API ------------------------------------------------------------------------------

    # -- runtime data (codegen.runtime): each returns the C's status name, "ok" or
    # "err_argument" (the workspace unchanged); AttributeError when the build has no such setter

    def _set(self, name: str, *arrays: tuple[Any, int]) -> str:
        fn = getattr(self.c.lib, f"{self.prefix}_set_{name}", None)
        if fn is None:
            raise AttributeError(f"{self.prefix}_set_{name}: not in this build (codegen.runtime "
                                 "of the model file)")
        bufs = [self._in(values, n)[0] for values, n in arrays]
        return self.codes.get(fn(self.ws, *bufs), "unknown")

    def set_parameters(self, p: Array) -> str:
        """``<name>_set_parameters``; the values are kept and set again after each
        :meth:`reset` (``<name>_init`` restores the model file's), so a closed loop runs with
        them."""
        status = self._set("parameters", (p, self.np))
        if status == "ok":
            self._parameters = np.array(p, dtype=float)
        return status

    def set_output_weights(self, q: Array) -> str:
        return self._set("output_weights", (q, self.ny))

    def set_input_rate_weights(self, r: Array) -> str:
        return self._set("input_rate_weights", (r, self.nu))

    def set_terminal_weights(self, qt: Array) -> str:
        return self._set("terminal_weights", (qt, self.ny))

    def set_input_weights(self, w: Array) -> str:
        return self._set("input_weights", (w, self.nu))

    def set_input_bounds(self, lo: Array, hi: Array) -> str:
        return self._set("input_bounds", (lo, self.nu), (hi, self.nu))

    def set_constraint_bounds(self, lo: Array, hi: Array) -> str:
        return self._set("constraint_bounds", (lo, self.ng), (hi, self.ng))

    def workspace_bytes(self) -> bytes:
        """The workspace struct's bytes (a setter that refuses must leave them unchanged)."""
        return bytes(self.c.ffi.buffer(self.ws))

    def reset(self, u_prev: Array) -> None:
        """``<name>_init``: set the previous input, cold-start the solver."""
        buf, _ = self._in(u_prev, self.nu)
        self._check(self._fn("init")(self.ws, buf), "init")
        if self._parameters is not None:
            self._set("parameters", (self._parameters, self.np))

    def step(self, x: Array, preview: Array) -> StepOutput:
        """``<name>_step`` with the references at ``k+1..k+N`` (``N x n_y``)."""
        return self._apply("step", x, preview)

    def prepare(self) -> str:
        """``<name>_prepare``: the part of the next step that needs no measurement; the C's
        status name (the one its feedback will return on an error)."""
        code = int(self._fn("prepare")(self.ws))
        return "solved" if code == 0 else self.codes.get(code, str(code))

    def feedback(self, x: Array, preview: Array) -> StepOutput:
        """``<name>_feedback``: the rest of the step at the measured ``x``, as :meth:`step`."""
        return self._apply("feedback", x, preview)

    def _apply(self, name: str, x: Array, preview: Array) -> StepOutput:
        xb, _ = self._in(x, self.nx)
        rb, _ = self._in(preview, self.horizon * self.nr)
        ub, u = self._out(self.nu)
        code = self._fn(name)(self.ws, xb, rb, ub)
        status = "solved" if code == 0 else self.codes.get(code, str(code))
        du = self._ws("du", self.n_var)
        return StepOutput(u.astype(np.float64), status, int(code), int(self.ws.iterations),
                          du[self.n_var - self.n_soft:])

    @property
    def u_prev(self) -> Array:
        return self._ws("u_prev", self.nu)

    def dynamics(self, x: Array, u: Array) -> Array:
        """``<name>_dynamics`` (with the workspace's runtime parameters when it has some)."""
        xb, _ = self._in(x, self.nx)
        ub, _ = self._in(u, self.nu)
        ob, out = self._out(self.nx)
        params = (self.ws.p,) if self.np else ()
        self._check(self._fn("dynamics")(xb, ub, *params, ob), "dynamics")
        return np.asarray(out, dtype=np.float64)

    def linearize(self, x: Array, u_op: Array) -> Linearization:
        """``<name>_linearize`` at ``(x, u_op)`` (sets the previous input to ``u_op``)."""
        self.reset(u_op)
        xb, xa = self._in(x, self.nx)
        self._check(self._fn("linearize")(self.ws, xb), "linearize")
        nx, nu, ny, ng = self.nx, self.nu, self.ny, self.ng
        return Linearization(
            x_op=xa.copy(), u_op=np.array(u_op, dtype=float), xdot=self._ws("xdot", nx),
            A_c=self._ws("A_c", nx * nx, (nx, nx)), B_c=self._ws("B_c", nx * nu, (nx, nu)),
            K_c=self._ws("K_c", nx), C_c=self._ws("C_c", ny * nx, (ny, nx)),
            D_c=self._ws("D_c", ny * nu, (ny, nu)), y_c=self._ws("y_c", ny),
            G_c=self._ws("G_c", ng * nx, (ng, nx)), H_c=self._ws("H_c", ng * nu, (ng, nu)),
            g_c=self._ws("g_c", ng))

    def discretize(self) -> Discretization:
        """``<name>_discretize`` of the current linearization."""
        self._check(self._fn("discretize")(self.ws), "discretize")
        nx, nu = self.nx, self.nu
        return Discretization(A_d=self._ws("A_d", nx * nx, (nx, nx)),
                              B_d=self._ws("B_d", nx * nu, (nx, nu)), K_d=self._ws("K_d", nx))

    def condense(self, x: Array, preview: Array, p_mask: Any, a_mask: Any) -> CondensedQP:
        """``<name>_condense`` after linearize and discretize; P is expanded from its packed
        values with the structural mask of :class:`~slmpcgen.formulations.layout.QpLayout`, A is
        the C's
        own (:meth:`constraint_matrix`: for the ``osqp`` backend that runs ``<name>_solve``
        once, which moves the C's OSQP on by one solve)."""
        xb, _ = self._in(x, self.nx)
        rb, _ = self._in(preview, self.horizon * self.nr)
        self._check(int(self._fn("condense")(self.ws, xb, rb)), "condense")
        P = np.zeros(p_mask.shape)
        P.T[p_mask.T] = self._ws("P_x", int(p_mask.sum()))
        P = P + np.triu(P, 1).T
        A = self.constraint_matrix(a_mask)
        absent = self._absent()  # given as the double build's (OSQP_INFTY, 1e30)

        def side(name: str) -> Array:
            value = self._ws(name, self.n_con)
            return np.where(value <= -absent, -INFINITY["double"],
                            np.where(value >= absent, INFINITY["double"], value))

        return CondensedQP(P=P, q=self._ws("q", self.n_var), A=A, l=side("l"), u=side("u"))

    def _absent(self) -> float:
        """The C's ``INFTY`` as read back: an absent side is +-INFTY of the C's type (1e17 in
        float, 9.99999984e16 as a float)."""
        return float(np.float32(INFINITY["float"])) if self.real == "float" else \
            INFINITY["double"]

    def stage_solution(self) -> tuple[Array, Array]:
        """The last step's whole solution of a sparse build whose solver keeps its stages
        (backend ``ipm``): the increments ``v`` (N, nu) and the stages ``z`` (N+1, nz, row 0
        the held ``z_0``), in double; with soft constraints ``v_i = [du_i; e_i]`` (N, nu +
        n_soft) and ``z_i = [x; u; s]``."""
        if not hasattr(self.ws, "z"):
            raise TypeError(f"{self.prefix}: this build's solver keeps no stages")
        n, nz, nv = self.horizon, *self._stage_sizes()
        z = np.vstack([self._ws("z0", nz), self._ws("z", n * nz, (n, nz))])
        return self._ws("vs" if "vs" in dir(self.ws) else "du", n * nv, (n, nv)), z

    def _stage_sizes(self) -> tuple[int, int]:
        """``<P>_SZ`` and ``<P>_SV`` of a sparse build: the stage's and its input's sizes."""
        return (int(getattr(self.c.lib, f"{self.prefix.upper()}_SZ")),
                int(getattr(self.c.lib, f"{self.prefix.upper()}_SV")))

    def stage_qp(self, x: Array, preview: Array, rate_weights: Array) -> StageQP:
        """``<name>_condense`` of the sparse formulation after linearize and discretize: the
        stage data the C's solver reads (its one stage's ``Az``, ``Bz``, ``bz``, Hessians and
        rows, repeated over the stages as :class:`StageQP` holds them, or along a plan every
        interval's; bounds at +-INFTY become +-inf). ``R`` is ``diag(rate_weights)`` (the model
        file's: compiled in, not readable here) unless the build keeps its weights in the
        workspace."""
        xb, _ = self._in(x, self.nx)
        rb, _ = self._in(preview, self.horizon * self.nr)
        self._check(int(self._fn("condense")(self.ws, xb, rb)), "condense")
        n, nu = self.horizon, self.nu
        nz, nv = self._stage_sizes()
        stages = int(getattr(self.c.lib, f"{self.prefix.upper()}_STAGES"))  # 1 or N
        stored = int(getattr(self.c.lib, f"{self.prefix.upper()}_STAGE_M"))  # at least 1
        m = self.ng + sum(1 for b in self.bounded_index if b >= 0) + 2 * self.n_soft
        infty = self._absent()

        def each(name: str, *shape: int) -> Array:
            """A stage array over the stages: its one copy repeated, or one per interval."""
            size = int(np.prod(shape))
            value = self._ws(name, stages * size, (stages, *shape))
            return np.broadcast_to(value, (n, *shape)).copy()

        def bound(name: str) -> Array:
            value = each(name, stored)[:, :m]
            return np.where(value <= -infty, -np.inf, np.where(value >= infty, np.inf, value))

        Q = np.zeros((n + 1, nz, nz))
        Q[1:] = each("qs", nz, nz)
        if stages == 1:  # the last stage's own Hessian
            Q[n] = self._ws("qn", nz * nz, (nz, nz))
        q = np.zeros((n + 1, nz))
        q[1:] = self._ws("qv", n * nz, (n, nz))
        D = np.zeros((n + 1, m, nz))
        D[1:] = each("drow", stored, nz)[:, :m]
        lo, hi = np.zeros((n + 1, m)), np.zeros((n + 1, m))
        lo[1:], hi[1:] = bound("dlo"), bound("dhi")
        members = dir(self.ws)
        if "rs" in members:  # mpc.scaling or soft: the solver reads R of the workspace
            r = np.diag(self._ws("rs", nv))
        else:
            r = np.diag(self._ws("r_weight", nu) if "r_weight" in members
                        else np.asarray(rate_weights, float))
        R = np.tile(r, (n, 1, 1))
        B = each("bz", nz, nv)
        if self.n_soft:  # stage 0: its own Bz (e sets the slacks), no weight on e
            B[0] = self._ws("bz0", nz * nv, (nz, nv))
            R[0, nu:, nu:] = 0.0
        return StageQP(z0=self._ws("z0", nz), A=each("az", nz, nz), B=B, b=each("bzc", nz),
                       Q=Q, q=q, R=R, D=D, lo=lo, hi=hi)

    def constraint_matrix(self, a_mask: Any) -> Array:
        """The constraint matrix of the QP in the workspace (after ``<name>_condense``) as the
        C's solver is given it, never rebuilt here.

        By the backend's :class:`~slmpcgen.backends.base.ConstraintAccess`: ``OPERATOR``
        (``active_set``): A is an operator over the condensing's blocks (never stored); its
        rows are read through ``<name>_qp_a_row``, the row function the solver calls.
        ``CSC_AFTER_SOLVE`` (``osqp``): A's CSC values ``ws->A_x``, which ``<name>_solve``
        writes from the blocks before handing the QP to OSQP, so the solve is run (its result
        is left in the workspace: a C step overwrites it) and ``A_x`` expanded with
        ``a_mask``. ``NONE``: a backend of QPs without rows (an empty A).
        """
        shape = tuple(a_mask.shape)
        A = np.zeros(shape)
        if self.constraint_access is ConstraintAccess.NONE or shape[0] == 0:
            if shape[0]:
                raise BuildError(f"the {self.backend!r} backend exposes no constraint matrix")
            return A
        if self.constraint_access is ConstraintAccess.CSC_AFTER_SOLVE:
            self._fn("solve")(self.ws)  # its status is that of the solver stage, not this one
            A.T[a_mask.T] = self._ws("A_x", int(a_mask.sum()))
            return A
        try:
            row_fn = self._fn("qp_a_row")
        except AttributeError:
            raise BuildError(f"{self.prefix}.h declares no {self.prefix}_qp_a_row: a folder "
                             "generated by an earlier slmpcgen, regenerate it") from None
        buf, out = self._out(self.n_var)
        for i in range(shape[0]):
            row_fn(self.ws, i, buf)
            A[i] = out
        return A

    def constraint_product_matrix(self) -> Array:
        """``active_set``: A assembled column by column from ``<name>_qp_a_product`` (the
        solver's ``A x``) applied to the unit vectors, for the QP in the workspace."""
        A = np.zeros((self.n_con, self.n_var))
        if self.n_con == 0:
            return A
        product = self._fn("qp_a_product")
        xb, x = self._out(self.n_var)
        ab, ax = self._out(self.n_con)
        for j in range(self.n_var):
            x[:] = 0
            x[j] = 1
            product(self.ws, xb, ab)
            A[:, j] = ax
        return A

    @property
    def n_blocks(self) -> int:
        """Blocks in ``ybl`` and ``gbl`` (the formulation's count)."""
        return self.formulation.blocks(int(self.horizon))

    def block_of(self, i: int, l: int) -> int:
        """The block of step ``i = 1..N`` and increment ``l < i`` (``<NAME>_BLOCK_OF``)."""
        return self.formulation.block_of(i, l)

    def set_plan(self, plan: Plan | None, shift: bool = True) -> None:
        """LTV: the plan the next condense or step shifts, from its predicted state (``None``:
        no plan, a cold start); mode sqp with ``shift=False``: the plan of a later SQP
        iteration, linearized along as it is from the measured state."""
        if not self.ltv:
            raise ValueError("set_plan: not an LTV controller")
        if not shift and not self.formulation.iterates:
            raise ValueError("set_plan: only mode sqp linearizes along an unshifted plan")
        if self.formulation.iterates:
            self.ws.plan_shift[0] = 1 if shift else 0
        self.ws.plan_warm[0] = 0 if plan is None else 1
        self.ws.prepared[0] = 0
        if plan is not None:
            arrays = [("plan_u", plan.u, self.horizon * self.nu),
                      ("plan_x", plan.x_next, self.nx)]
            if self.formulation.kind == "sparse":  # its plan keeps the predicted states
                if plan.states is None:
                    raise ValueError("set_plan: a sparse build's plan needs its predicted "
                                     "states")
                arrays.append(("plan_xs", plan.states, self.horizon * self.nx))
            for name, values, n in arrays:
                buf, _ = self._in(values, n)
                self.c.ffi.memmove(getattr(self.ws, name), buf, self.c.ffi.sizeof(buf))

    def sqp_iterations(self) -> int:
        """Mode sqp: the SQP iterations the last step ran (0 after a failure at the first)."""
        if not self.formulation.iterates:
            raise ValueError("sqp_iterations: not an SQP controller")
        return int(self.ws.sqp_iterations[0])

    def plan(self) -> Plan | None:
        """LTV: the plan the last step left (``None`` when it left none)."""
        if not self.ltv or not self.ws.plan_warm[0]:
            return None
        states = self._ws("plan_xs", self.horizon * self.nx, (self.horizon, self.nx)) \
            if self.formulation.kind == "sparse" else None
        return Plan(u=self._ws("plan_u", self.horizon * self.nu, (self.horizon, self.nu)),
                    x_next=self._ws("plan_x", self.nx), states=states)
