"""The emission context: everything the templates of one controller print, prepared once.

:func:`slmpcgen.codegen.emit.emission_context` builds it from the validated spec, the symbolic
model, the QP layout, the formulation and the backend; templates receive its fields (and the
backend's own variables, :attr:`EmissionContext.solver`) as their names, and only loop over
them and test booleans.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields

from slmpcgen.codegen.cprint import CFunction
from slmpcgen.codegen.creal import Real
from slmpcgen.codegen.templates import PadeRow
from slmpcgen.codegen.workspace import Member


@dataclass(frozen=True)
class EmissionContext:
    """What the templates print (see the module docstring). Strings named like C arrays are
    comma-separated C literals."""

    # -- names, types and the linear-algebra kernels (linalg_context)
    banner: str
    prefix: str
    PREFIX: str
    real: Real
    f: str  # the literal suffix of the real type
    max_n: int
    header: str
    source: str
    pade: tuple[PadeRow, ...]
    pade_degrees: str
    pade_last: int
    # -- sizes
    nx: int
    nu: int
    ny: int
    ng: int
    horizon: int
    n_var: int
    n_con: int
    p_nnz: int
    a_nnz: int
    nz: int
    naug: int
    ns: int
    ns_dim: int
    nb: int
    nb_dim: int
    n_g_rows: int
    n_du: int
    n_soft: int
    soft_rows: int
    slack_rows: int
    n_blocks: int
    # -- constants
    infty: str
    soft_g: str
    soft_of: str
    soft_linear: str
    soft_quadratic: str
    soft_names: str
    sample_time: str
    q_weights: str
    r_weights: str
    terminal_weights: str | None  # mpc.terminal_weights as C literals, None when not written
    input_weights: str | None  # mpc.input_weights, None when not written
    terminal_lqr: bool  # mpc.terminal: lqr (slmpcgen/formulations/terminal.py)
    terminal_hessian: str  # its H, T - I and E (NZ x NZ, row-major) as C literals, or ""
    terminal_on_gradient: str
    terminal_on_drift: str
    scaling: bool  # mpc.scaling is written: the QP in scaled variables
    state_scales: str  # its factors as C literals ("" without it)
    input_scales: str
    r_stage: str  # where the sparse solver reads R: "ws->rs" (scaled, or soft) or the weights
    stage_states: str  # the sparse backend's member of the last solution's stages z_1..z_N
    r_columns: str  # the macro of the columns of a row of r: <NAME>_NY, or <NAME>_NR
    np: int  # runtime parameters (arguments of the model functions, ws->p)
    runtime_parameters: tuple[str, ...]  # their names, in order
    p_defaults: str  # their model-file values as C literals
    p_arg: str  # ", p" in a model function call when there are runtime parameters, else ""
    runtime_weights: bool  # codegen.runtime has weights: in the workspace, with setters
    runtime_bounds: bool  # codegen.runtime has bounds
    weights_at: str  # where the condensing reads the weights: "<name>_" (static) or "ws->"
    bounds_at: str  # where it reads the bounds
    u_lower: str
    u_upper: str
    bounded_index: str
    bounded_inputs: str
    g_lower: str
    g_upper: str
    g_names: str
    mass_rows: str
    mass_names: str
    max_iter: int
    example_x0: str
    example_u0: str
    example_r: str
    # -- the model's functions and the header's legend
    functions: tuple[CFunction, ...]
    legend: tuple[str, ...]
    reference_columns: tuple[str, ...]  # the columns of a reference row, in order, with units
    untracked_outputs: tuple[str, ...]  # outputs with track: false (no reference column)
    time_unit: str
    # -- the workspace
    members: tuple[Member, ...]
    scratch: tuple[tuple[str, tuple[Member, ...]], ...]
    opaque_fields: tuple[tuple[str, str, str], ...]
    # -- the formulation
    mode: str
    ltv: bool  # linearized along the plan (the formulation's capability)
    iterates: bool  # the along-plan QP iterated per step (mode sqp)
    sqp_iterations: int  # mpc.sqp_iterations
    sqp_tolerance: str  # mpc.sqp_tolerance as a C literal
    integrator: str  # mpc.integrator (along a plan)
    rk4: bool  # along a plan with mpc.integrator: rk4
    rk4_steps: int  # mpc.rk4_steps
    solver_prepares: bool  # the backend factors P in <p>_solver_prepare (base.SolverBackend)
    solve_prepared: str  # the C function the feedback solves with
    phase_lines: tuple[str, ...]  # the header's lines on what prepare and feedback hold
    sparse: bool  # the stage-wise QP (mpc.formulation: sparse)
    stage_rows: int  # its rows per stage, NG + the bounded inputs + 2 per soft (at least 1)
    stage_size: int  # its stage z = [x; u_prev; s]: NX + NU + NSOFT
    stage_inputs: int  # its v = [du; e]: NU + NSOFT
    # -- the backend, as the controller's own files speak of it
    backend: str
    backend_summary: str
    backend_instances: str
    status_comment: str
    iterations_comment: str
    condense_note: str
    header_template: str | None
    backend_includes: tuple[str, ...]
    # -- the build files
    our_sources: tuple[str, ...]
    include_dirs: tuple[str, ...]
    vendor: str
    vendor_sources: tuple[tuple[str, str], ...]
    vendor_cmake_flags: tuple[tuple[str, str], ...]  # CMake lists: ;-separated options
    # -- the backend's own variables, for its templates
    solver: Mapping[str, object]

    def names(self, backend_template: bool = False) -> dict[str, object]:
        """The names a template sees: every field, and for a backend's own template also the
        backend's variables (which take precedence, as its templates are written for them)."""
        names: dict[str, object] = {f.name: getattr(self, f.name) for f in fields(self)}
        if backend_template:
            names.update(self.solver)
        return names
