"""Validated spec -> the generated C folder: emission context, the list of files, writing them.

The files every controller has are :data:`OUTPUT_FILES` (the condensing's template is the
formulation's, :attr:`~slmpcgen.formulations.base.Formulation.condense_template`); the
backend's follow, from its :attr:`~slmpcgen.backends.base.SolverBackend.files`; both come
from the tables of :mod:`slmpcgen.formulations.registry` and :mod:`slmpcgen.backends.registry`
and nowhere else. Everything is rendered into a staging folder and installed into the output
folder by :mod:`slmpcgen.codegen.output` (which never deletes or overwrites what is not ours,
and writes the folder's manifest, :mod:`slmpcgen.codegen.manifest`). User text reaches the
generated files only as the model file's name in the banner, reduced to
:func:`slmpcgen.codegen.output.safe_text`.

Templates get everything already computed (:class:`~slmpcgen.codegen.context.EmissionContext`:
sizes, constants as C literals, members of the workspace); they only loop and test booleans.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numpy as np
import sympy as sp

from slmpcgen import __version__
from slmpcgen.backends.base import BackendBuild, SolverBackend
from slmpcgen.backends.registry import backend as backend_of
from slmpcgen.backends.registry import backend_for
from slmpcgen.codegen.cmodel import legend, model_functions
from slmpcgen.codegen.context import EmissionContext
from slmpcgen.codegen.cprint import CodegenError, argument_symbols, straight_line
from slmpcgen.codegen.creal import INFINITY, LARGEST, PRECISION_OF, Real, Side, inward, literal
from slmpcgen.codegen.files import CONDENSE_FILE as CONDENSE_FILE  # re-exported
from slmpcgen.codegen.files import MAKE_PRODUCTS as MAKE_PRODUCTS  # re-exported
from slmpcgen.codegen.files import OUTPUT_FILES, controller_files, our_sources
from slmpcgen.codegen.files import output_file_names as output_file_names  # re-exported
from slmpcgen.codegen.manifest import build_record
from slmpcgen.codegen.manifest import folder_backend as folder_backend  # re-exported
from slmpcgen.codegen.manifest import folder_mode as folder_mode  # re-exported
from slmpcgen.codegen.manifest import folder_real as folder_real  # re-exported
from slmpcgen.codegen.manifest import folder_sources as folder_sources  # re-exported
from slmpcgen.codegen.output import OutputError as OutputError  # re-exported: defined there
from slmpcgen.codegen.output import check_target, install, safe_text, staging_folder
from slmpcgen.codegen.templates import PadeRow, linalg_context, render
from slmpcgen.codegen.workspace import (
    Member,
    common_members,
    group_bytes,
    runtime_members,
    scratch_groups,
    struct_bytes,
)
from slmpcgen.errors import ModelFileError
from slmpcgen.formulations.base import Formulation
from slmpcgen.formulations.choice import resolve, with_backend
from slmpcgen.formulations.layout import QpLayout, make_layout
from slmpcgen.formulations.registry import formulation as formulation_of
from slmpcgen.formulations.registry import has_formulation
from slmpcgen.formulations.terminal import TerminalCost
from slmpcgen.model.numeric import NumericModel, initial_conditions
from slmpcgen.model.spec import Backend, Mode, ModelSpec
from slmpcgen.model.symbolic import SymbolicModel, build_symbolic


@dataclass(frozen=True)
class Generated:
    """What :func:`generate` wrote: the files now in the folder (its manifest aside)."""

    folder: Path
    files: tuple[Path, ...]
    workspace_bytes: int
    solver_bytes: int
    seconds: float
    removed: tuple[Path, ...] = ()  # files of the folder's previous build it does not make


def _bound(value: float, real: Real, side: Side) -> float:
    """A bound as the C holds it: +-INFINITY[real] when absent (infinite, or at or beyond it),
    else the nearest ``real`` on the inside (:func:`slmpcgen.codegen.creal.inward`)."""
    big = INFINITY[real]
    if not -big < value < big:
        return math.copysign(big, value)
    return inward(value, real, side)


def _bound_lists(spec: ModelSpec, layout: QpLayout,
                 real: Real) -> dict[str, tuple[float, ...]]:
    """``u_lower``, ``u_upper``, ``g_lower`` and ``g_upper`` as the C holds them. A pair that
    crosses once rounded inward (closer than one float ulp, or equal and not representable) is
    the model file's error, naming its key."""
    inputs = tuple(f"input_bounds.{name}" for name in spec.inputs)
    constraints = tuple(f"constraints.{c.name}" + (".bounds" if c.soft is not None else "")
                        for c in spec.constraints)
    out: dict[str, tuple[float, ...]] = {}
    for what, lowers, uppers, keys in (("u", layout.u_lower, layout.u_upper, inputs),
                                       ("g", layout.g_lower, layout.g_upper, constraints)):
        lower = tuple(_bound(v, real, "lower") for v in lowers)
        upper = tuple(_bound(v, real, "upper") for v in uppers)
        for key, low, high, user_low, user_high in zip(keys, lower, upper, lowers, uppers):
            if low > high:
                raise ModelFileError(
                    spec.file, key,
                    f"no {PRECISION_OF[real]} value lies within [{user_low!r}, {user_high!r}] "
                    f"(the nearest inside are {literal(low, real)} > {literal(high, real)}): "
                    "widen the bounds or build in double")
        out[f"{what}_lower"], out[f"{what}_upper"] = lower, upper
    return out


def _constants(spec: ModelSpec, key: str, values: Iterable[float], real: Real,
               names: Sequence[str] | None = None) -> str:
    """The C literals of ``values`` (entries of the model file's ``key``), comma-separated; a
    value beyond the type's range is the model file's error, naming the entry."""
    out = []
    for i, value in enumerate(values):
        try:
            out.append(literal(value, real))
        except ValueError as exc:
            entry = f"{key}.{names[i]}" if names is not None else f"{key}[{i}]"
            raise ModelFileError(spec.file, entry, _range_reason(str(exc), real)) from None
    return ", ".join(out)


def _terminal_constants(spec: ModelSpec, terminal: TerminalCost | None, name: str,
                        real: Real) -> str:
    """One of the LQR terminal cost's ``NZ x NZ`` matrices as row-major C literals ("" without
    ``mpc.terminal``)."""
    if terminal is None:
        return ""
    values = np.asarray(getattr(terminal, name), dtype=float).reshape(-1)
    return _constants(spec, "mpc.terminal", values, real)


def _range_reason(problem: str, real: Real, note: str = "") -> str:
    return (f"{problem} (the largest {PRECISION_OF[real]} is {LARGEST[real]:.8g}){note}; "
            "build in double (codegen.precision, --precision) or rescale the model")


def _model_constant_error(spec: ModelSpec, model: SymbolicModel, real: Real,
                          error: CodegenError) -> ModelFileError:
    """The model file's entry whose C (value or Jacobian, after sympy's folding) prints a
    constant beyond the range of ``real``: each entry is printed alone until one fails."""
    rename = {**argument_symbols(model.x, "x"), **argument_symbols(model.u, "u"),
              **argument_symbols(model.v, "v"), **argument_symbols(model.p, "p")}
    groups: list[tuple[str, list[sp.Expr]]] = [
        (f"dynamics.{s}", [model.f[i], *model.f_x.row(i), *model.f_u.row(i)])
        for i, s in enumerate(spec.states)]
    if model.mass is not None:
        assert model.mv_x is not None and model.mv_u is not None
        groups.append(("mass_matrix.matrix", [*model.mass, *model.mv_x, *model.mv_u]))
    groups += [(f"outputs.{name}", [model.y[i], *model.y_x.row(i), *model.y_u.row(i)])
               for i, (name, _) in enumerate(spec.outputs)]
    groups += [(f"{'definitions' if c.kind == 'definition' else 'constraints'}.{c.name}",
                [model.g[i], *model.g_x.row(i), *model.g_u.row(i)])
               for i, c in enumerate(spec.constraints)]
    huge = [f"parameters.{name} = {value!r}" for name, value in spec.parameters
            if abs(value) > LARGEST[real]]
    note = f", from {', '.join(huge)}" if huge else ""
    for key, exprs in groups:
        try:
            straight_line("check", "", ("x", "u", "v", "p"), exprs, rename, real)
        except CodegenError as exc:
            return ModelFileError(spec.file, key, _range_reason(str(exc), real, note))
    key = huge[0].split(" = ")[0] if huge else "codegen.precision"
    return ModelFileError(spec.file, key, _range_reason(str(error), real))


def _reference_columns(spec: ModelSpec, layout: QpLayout) -> tuple[str, ...]:
    """The header's names of the columns of a row of ``r``, with their units."""
    named = [(n, n) for n in spec.output_names]
    if layout.input_weights is not None:
        named += [(f"{n} (input reference)", n) for n in spec.inputs]
    return tuple(f"{label} [{spec.units.unit(n)}]" if spec.units.unit(n) else label
                 for label, n in named)


def workspace_members(spec: ModelSpec, layout: QpLayout, backend: SolverBackend,
                      formulation: Formulation) -> tuple[Member, ...]:
    """The workspace arrays: the controller's, then the backend's and the formulation's, reals
    before ints (sizes at least 1: C has no empty arrays)."""
    p = spec.name
    own, plan = backend.members(p, layout), formulation.members(p, layout)
    reals = [m for m in (*own, *plan) if m.ctype != "int"]
    ints = [m for m in (*plan, *own) if m.ctype == "int"]  # the formulation's flag first
    return (*common_members(p, layout, formulation.blocks(layout.horizon),
                            condensed=formulation.kind == "condensed"),
            *runtime_members(p, layout, spec.codegen.runtime, len(spec.runtime_parameters)),
            *reals, *ints)


def workspace_bytes(spec: ModelSpec, layout: QpLayout, real: Real,
                    backend: Backend | SolverBackend, mode: Mode = "slmpc") -> int:
    """sizeof the workspace struct: its arrays, two ints and the scratch union (the largest of
    the stage scratch groups and the backend's work)."""
    chosen = backend if isinstance(backend, SolverBackend) else backend_of(backend)
    formulation = formulation_of(mode, chosen.serves)
    groups = scratch_groups(spec.name, layout) + formulation.scratch(spec.name, layout)
    scratch = [group_bytes(fields, real) for _, fields in groups]
    scratch.append(chosen.work_bytes(layout, real))
    return struct_bytes(workspace_members(spec, layout, chosen, formulation), scratch, real)


def emission_context(spec: ModelSpec, model: SymbolicModel, layout: QpLayout,
                     real: Real = "double", backend: Backend | None = None,
                     mode: Mode | None = None) -> EmissionContext:
    """Everything the templates print, prepared."""
    p = spec.name
    spec = with_backend(spec, backend)
    chosen = backend_for(spec.solver.backend, spec.mpc.formulation)
    formulation = formulation_of(spec.mpc.mode if mode is None else mode, chosen.serves)
    bounded = {inp: k for k, inp in enumerate(layout.bounded_inputs)}
    bounds = _bound_lists(spec, layout, real)
    try:
        functions = model_functions(model, real)
    except CodegenError as exc:  # a constant beyond float's range, after sympy's folding
        raise _model_constant_error(spec, model, real, exc) from None
    soft = [spec.constraints[c] for c in layout.soft]
    soft_keys = [f"constraints.{c.name}.soft" for c in soft]
    weights_at = "ws->" if "weights" in spec.codegen.runtime else f"{p}_"
    terminal = layout.terminal_cost
    if spec.mpc.terminal is not None and terminal is None:
        raise ValueError("mpc.terminal needs the layout's designed terminal cost: "
                         "make_layout(spec, model)")
    x0, u0 = initial_conditions(spec)
    y0 = NumericModel(model).outputs(x0, u0)
    vendor = chosen.vendor_sources(real)
    linalg = linalg_context(p, real, spec.nx + spec.nu + 1)
    return EmissionContext(
        banner=f"{stamp(spec)} Do not edit: regenerate with slmpcgen build.",
        prefix=p, PREFIX=p.upper(), real=real, f=str(linalg["f"]),
        max_n=int(cast(int, linalg["max_n"])), header=str(linalg["header"]),
        source=str(linalg["source"]), pade=cast(tuple[PadeRow, ...], linalg["pade"]),
        pade_degrees=str(linalg["pade_degrees"]), pade_last=cast(int, linalg["pade_last"]),
        nx=layout.nx, nu=layout.nu, ny=layout.ny, ng=layout.ng, horizon=layout.horizon,
        n_var=layout.n_var, n_con=layout.n_con,
        p_nnz=int(layout.p_pattern().sum()), a_nnz=int(layout.a_pattern().sum()),
        nz=layout.nx + layout.nu, naug=layout.nx + layout.nu + 1,
        ns=len(model.mass_index), ns_dim=max(1, len(model.mass_index)),
        nb=len(layout.bounded_inputs), nb_dim=max(1, len(layout.bounded_inputs)),
        n_g_rows=layout.n_g_rows, n_du=layout.n_du, n_soft=layout.n_soft,
        soft_rows=layout.soft_rows, slack_rows=layout.slack_rows,
        n_blocks=formulation.blocks(layout.horizon),
        infty=literal(INFINITY[real], real),
        soft_g=", ".join(str(c) for c in layout.soft),
        soft_of=", ".join(str(layout.soft.index(c)) if c in layout.soft else "-1"
                          for c in range(layout.ng)),
        soft_linear=", ".join(_constants(spec, k, [w], real, ["linear"])
                              for k, w in zip(soft_keys, layout.soft_linear)),
        soft_quadratic=", ".join(_constants(spec, k, [w], real, ["quadratic"])
                                 for k, w in zip(soft_keys, layout.soft_quadratic)),
        soft_names=", ".join(spec.constraints[c].name for c in layout.soft),
        sample_time=_constants(spec, "mpc", [layout.sample_time], real, ["sample_time"]),
        q_weights=_constants(spec, "mpc.output_weights", layout.output_weights, real),
        r_weights=_constants(spec, "mpc.input_rate_weights", layout.input_rate_weights, real),
        terminal_weights=None if layout.terminal_weights is None else _constants(
            spec, "mpc.terminal_weights", layout.terminal_weights, real),
        input_weights=None if layout.input_weights is None else _constants(
            spec, "mpc.input_weights", layout.input_weights, real),
        terminal_lqr=terminal is not None,
        terminal_hessian=_terminal_constants(spec, terminal, "hessian", real),
        terminal_on_gradient=_terminal_constants(spec, terminal, "on_gradient", real),
        terminal_on_drift=_terminal_constants(spec, terminal, "on_drift", real),
        scaling=layout.input_scales is not None,
        state_scales="" if layout.state_scales is None else _constants(
            spec, "mpc.scaling", layout.state_scales, real, spec.states),
        input_scales="" if layout.input_scales is None else _constants(
            spec, "mpc.scaling", layout.input_scales, real, spec.inputs),
        r_stage="ws->rs" if layout.input_scales is not None or layout.n_soft
        else f"{weights_at}r_weight",
        r_columns=f"{p.upper()}_NR" if layout.input_weights is not None else f"{p.upper()}_NY",
        np=len(spec.runtime_parameters),
        runtime_parameters=tuple(r.name for r in spec.runtime_parameters),
        p_defaults=", ".join(_constants(spec, f"parameters.{r.name}", [r.value], real)
                             for r in spec.runtime_parameters),
        p_arg=", p" if spec.runtime_parameters else "",
        runtime_weights="weights" in spec.codegen.runtime,
        runtime_bounds="bounds" in spec.codegen.runtime,
        weights_at=weights_at,
        bounds_at="ws->" if "bounds" in spec.codegen.runtime else f"{p}_",
        # rounded inward: an input clipped to them never leaves the model file's bounds
        u_lower=", ".join(literal(v, real) for v in bounds["u_lower"]),
        u_upper=", ".join(literal(v, real) for v in bounds["u_upper"]),
        bounded_index=", ".join(str(bounded.get(i, -1)) for i in range(layout.nu)),
        bounded_inputs=", ".join(str(i) for i in layout.bounded_inputs) or "0",
        g_lower=", ".join(literal(v, real) for v in bounds["g_lower"]),
        g_upper=", ".join(literal(v, real) for v in bounds["g_upper"]),
        g_names=", ".join(c.name for c in spec.constraints),
        mass_rows=", ".join(str(i) for i in model.mass_index),
        mass_names=", ".join(spec.states[i] for i in model.mass_index),
        max_iter=spec.solver.max_iter,
        example_x0=_constants(spec, "simulation.initial_state", x0, real),
        example_u0=_constants(spec, "simulation.initial_input", u0, real),
        example_r=_constants(spec, "outputs", y0, real, spec.output_names) + (
            "" if layout.input_weights is None else
            ", " + _constants(spec, "simulation.initial_input", u0, real)),
        functions=functions, legend=legend(model),
        reference_columns=_reference_columns(spec, layout),
        untracked_outputs=tuple(n for n, _ in spec.untracked), time_unit=spec.units.time,
        members=workspace_members(spec, layout, chosen, formulation),
        scratch=scratch_groups(p, layout) + formulation.scratch(p, layout),
        opaque_fields=chosen.opaque_fields(p),
        mode=formulation.mode, ltv=formulation.along_plan,
        iterates=formulation.iterates, sqp_iterations=spec.mpc.sqp_iterations,
        sqp_tolerance=literal(spec.mpc.sqp_tolerance, real),
        integrator=layout.integrator,
        rk4=formulation.along_plan and layout.integrator == "rk4",
        rk4_steps=layout.rk4_steps,
        solver_prepares=chosen.prepares,
        solve_prepared=f"{p}_solve_prepared" if chosen.prepares else f"{p}_solve",
        phase_lines=phase_lines(formulation, chosen, spec.mpc.sqp_iterations),
        sparse=formulation.kind == "sparse", stage_states=chosen.stage_states,
        stage_rows=max(layout.stage_rows, 1),
        stage_size=layout.stage_size, stage_inputs=layout.stage_inputs,
        backend=chosen.name, backend_summary=chosen.summary,
        backend_instances=chosen.instances.format(p=p), status_comment=chosen.status_comment,
        iterations_comment=chosen.iterations_comment,
        condense_note=chosen.condense_note.format(p=p),
        header_template=chosen.header_template, backend_includes=chosen.includes(p),
        our_sources=tuple(s.format(p=p) for s in our_sources(chosen)),
        include_dirs=chosen.include_dirs, vendor=chosen.vendor,
        vendor_sources=tuple((v.path.format(p=p), v.flags) for v in vendor),
        # CMake lists are ;-separated: one option per element
        vendor_cmake_flags=tuple((v.path.format(p=p), ";".join(v.flags.split()))
                                 for v in vendor if v.flags),
        solver=chosen.context(BackendBuild(spec, model, layout, real)),
    )


def phase_lines(formulation: Formulation, backend: SolverBackend,
                sqp_iterations: int) -> tuple[str, ...]:
    """The header's account of what ``<p>_prepare`` and ``<p>_feedback`` do in this build
    (``docs/method.md``, the real-time-iteration split)."""
    if not formulation.along_plan:
        return ("prepare: nothing (this mode linearizes at the measured state);",
                "feedback: the whole step: linearize and discretize at x, condense, solve.")
    factor = (" and the solver's Cholesky factorization of P" if backend.prepares else "")
    if formulation.kind == "sparse":
        lines = ["prepare: every interval linearized and discretized along the shifted plan, at",
                 "    the states it predicted, and every stage's data;",
                 "feedback: z_0 from x, the gradients and the bounds, the solve, the plan;"]
    else:
        lines = ["prepare: every interval linearized and discretized along the shifted plan from",
                 "    the state it predicted, the blocks of the prediction and P" + factor + ";",
                 "feedback: the free response from x, q and the bounds, the solve"
                 + ("" if backend.prepares else " (with its factorization)") + ", the plan;"]
    if formulation.iterates and sqp_iterations > 1:
        lines.append(f"    then up to {sqp_iterations - 1} more SQP iterations, each a "
                     "prepare and a feedback at x;")
    lines.append("without a plan (the first step, after an error) feedback does it all at x.")
    return tuple(lines)


def stamp(spec: ModelSpec) -> str:
    """The banner's first sentence, which names the model file and its sha256 (read back by
    ``slmpcgen validate``). The file's name is the user's text: only its characters in
    :data:`slmpcgen.codegen.output.SAFE_CHARACTERS` are kept (the others become ``_``, and the
    banner
    says so), so it can end no comment and start no command in C, Make or CMake."""
    name = Path(spec.file).name
    safe = safe_text(name)
    note = "" if safe == name else (" (characters of the file name other than "
                                    "A-Za-z0-9._+- replaced by _)")
    return f"Generated by slmpcgen {__version__} from {safe} (sha256 {spec.sha256}){note}."


def generate(spec: ModelSpec, folder: Path, real: Real | None = None,
             backend: Backend | None = None, mode: Mode | None = None) -> Generated:
    """Write the generated controller of ``spec`` into ``folder``.

    Everything is rendered into a staging folder beside ``folder``, then installed by
    :func:`slmpcgen.codegen.output.install`: ``folder`` must not exist, be empty or carry the
    manifest of an earlier build, and no file of the user's is replaced or removed (an
    :class:`OutputError` otherwise, before anything is changed). ``real``, ``backend`` and
    ``mode`` override the model file's ``codegen.precision``, ``solver.backend`` and
    ``mpc.mode``.
    """
    start = time.perf_counter()
    real = spec.codegen.real if real is None else real
    if backend is None:  # mpc.formulation: auto is chosen here
        spec = resolve(spec, real)
    spec = with_backend(spec, backend)  # an overriding backend and the kind of QP it solves
    chosen = backend_for(spec.solver.backend, spec.mpc.formulation)
    chosen_mode = spec.mpc.mode if mode is None else mode
    if not has_formulation(chosen_mode, chosen.serves):
        raise ModelFileError(spec.file, "mpc.mode", f"backend {chosen.name} solves the "
                             f"{chosen.serves} QP, which is not built for mode {chosen_mode!r} "
                             "yet")
    formulation = formulation_of(chosen_mode, chosen.serves)
    layout = make_layout(spec, sizes_only=True)
    if (refusal := chosen.refuse(spec, layout)) is not None:
        raise ModelFileError(spec.file, *refusal)
    check_target(folder)  # refuse a folder that is not ours before the work
    model = build_symbolic(spec)
    if spec.mpc.terminal is not None:  # the LQR terminal cost is designed from the model
        layout = make_layout(spec, NumericModel(model))
    context = emission_context(spec, model, layout, real, None, formulation.mode)
    p = spec.name
    with staging_folder(folder) as stage:
        names: list[str] = []
        try:
            for index, file in enumerate(controller_files(chosen, formulation)):
                own = index > len(OUTPUT_FILES)  # the backend's files come last
                text = render(file.template, context.names(backend_template=own),
                              chosen.template_folder if own else None)
                name = file.name.format(p=p)
                (stage / name).write_text(text, encoding="utf-8")
                names.append(name)
        except OSError as exc:
            raise OutputError(f"{stage}: cannot write ({exc.strerror})") from None
        vendor_files, solver_bytes = chosen.write_vendor(BackendBuild(spec, model, layout, real),
                                                         stage)
        names += [f.relative_to(stage).as_posix() for f in vendor_files]
        ws_bytes = workspace_bytes(spec, layout, real, chosen, formulation.mode)
        sizes = {"nx": layout.nx, "nu": layout.nu, "ny": layout.ny, "ng": layout.ng,
                 "horizon": layout.horizon, "n_var": layout.n_var, "n_con": layout.n_con,
                 "n_soft": layout.n_soft, "workspace_bytes": ws_bytes,
                 "solver_bytes": solver_bytes}
        sources = (*((s, "") for s in context.our_sources), *context.vendor_sources)
        record = build_record(spec, formulation.name, formulation.mode, chosen.name, real,
                              sizes, sources, chosen.include_dirs)
        installed = install(stage, folder, names, record)
    return Generated(folder, installed.files, ws_bytes, solver_bytes,
                     time.perf_counter() - start, installed.removed)


def folder_digest(folder: Path) -> str:
    """SHA-256 over every file's relative path and bytes (to compare two generations)."""
    digest = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(folder)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()
