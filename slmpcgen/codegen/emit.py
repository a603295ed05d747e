"""Validated spec -> the generated C folder: emission context, the list of files, writing them.

The list of templates and the files they become lives in :data:`OUTPUT_FILES` and nowhere
else. Everything is rendered into a staging folder and installed into the output folder by
:mod:`slmpcgen.codegen.output` (which never deletes or overwrites what is not ours, and writes the
folder's manifest). User text reaches the generated files only as the model file's name in
the banner, reduced to :func:`slmpcgen.codegen.output.safe_text`.

Templates get everything already computed (sizes, constants as C literals, members of the
workspace); they only loop and test booleans. The QP formulation (``condensed.c.j2``), the
solver backend (``osqp_solver.c.j2`` with :mod:`slmpcgen.backends.osqp`) and the model
(``model.c.j2``) are separate files, so another formulation or backend replaces one of them.
"""

from __future__ import annotations

import hashlib
import math
import re
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import sympy as sp

from slmpcgen import __version__
from slmpcgen.backends.osqp import (
    OSQP_SOURCES,
    clash_reason,
    generate_osqp,
    name_clash,
    osqp_sources,
)
from slmpcgen.backends.qp_dense import QP_DENSE_FILES, qp_dense_context
from slmpcgen.codegen.cmodel import legend, model_functions
from slmpcgen.codegen.cprint import CodegenError, argument_symbols, straight_line
from slmpcgen.codegen.creal import INFINITY, LARGEST, PRECISION_OF, Real, Side, inward, literal
from slmpcgen.codegen.output import MANIFEST, check_target, install, safe_text, staging_folder
from slmpcgen.codegen.output import (
    OutputError as OutputError,  # re-exported: it used to be defined here
)
from slmpcgen.errors import ModelFileError, escaped
from slmpcgen.formulations.layout import QpLayout, make_layout
from slmpcgen.limits import MAX_GENERATED_FILE_BYTES
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import Backend, ModelSpec
from slmpcgen.model.symbolic import SymbolicModel, build_symbolic
from slmpcgen.model.yamlio import read_limited
from slmpcgen.native.cbuild import linalg_context, render
from slmpcgen.tools.simulate import initial_conditions

#: (template, output file name with {p} for the prefix), in the order they are written: the
#: files every controller has, then those of its solver backend.
#: The condensing template of each mode (``mpc.mode``): it replaces ``condensed.c.j2``.
FORMULATIONS: dict[str, str] = {"slmpc": "condensed.c.j2", "ltv": "condensed_ltv.c.j2"}

OUTPUT_FILES: tuple[tuple[str, str], ...] = (
    ("controller.h.j2", "{p}.h"),
    ("data.h.j2", "{p}_data.h"),
    ("controller.c.j2", "{p}.c"),
    ("condensed.c.j2", "{p}_condense.c"),
    ("model.h.j2", "{p}_model.h"),
    ("model.c.j2", "{p}_model.c"),
    ("linalg.h.j2", "{p}_linalg.h"),
    ("linalg.c.j2", "{p}_linalg.c"),
    ("Makefile.j2", "Makefile"),
    ("cmake.j2", "{p}.cmake"),
    ("example_main.c.j2", "example_main.c"),
)
BACKEND_FILES: dict[Backend, tuple[tuple[str, str], ...]] = {
    "osqp": (("osqp_solver.c.j2", "{p}_solver.c"),),
    "active_set": (("active_set_solver.c.j2", "{p}_solver.c"),
                   *((t, o.replace("{prefix}", "{p}")) for t, o in QP_DENSE_FILES.items())),
}
#: Our C sources (compiled with the strict flags); OSQP's live under osqp/.
COMMON_SOURCES = ("{p}.c", "{p}_condense.c", "{p}_solver.c", "{p}_model.c", "{p}_linalg.c")
BACKEND_SOURCES: dict[Backend, tuple[str, ...]] = {"osqp": (), "active_set": ("{p}_qp_dense.c",)}


def our_sources(backend: Backend) -> tuple[str, ...]:
    """Our C sources of a controller with this backend (``{p}`` for the prefix)."""
    return COMMON_SOURCES + BACKEND_SOURCES[backend]


#: What the generated Makefile builds in the folder besides each source's object (``.o``).
MAKE_PRODUCTS = ("lib{p}.a", "example_main")


def output_file_names(prefix: str, backend: Backend) -> tuple[str, ...]:
    """Every name a build with ``backend`` puts in its folder, relative, in the order of
    :data:`OUTPUT_FILES` (every mode writes the same names): our templates' files, OSQP's
    sources (backend ``osqp``), the manifest, and what ``make`` builds there. Two equal names
    (case folded) mean one file would overwrite another (``spec`` refuses such model names)."""
    files = [out.format(p=prefix) for _, out in (*OUTPUT_FILES, *BACKEND_FILES[backend])]
    if backend == "osqp":
        files += [src.format(p=prefix) for src, _ in OSQP_SOURCES]
    files.append(MANIFEST)
    files += [f"{f[:-2]}.o" for f in files if f.endswith(".c")]
    files += [product.format(p=prefix) for product in MAKE_PRODUCTS]
    return tuple(files)


@dataclass(frozen=True)
class Member:
    """One array of the workspace struct."""

    ctype: str
    name: str
    size: int
    comment: str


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


def _range_reason(problem: str, real: Real, note: str = "") -> str:
    return (f"{problem} (the largest {PRECISION_OF[real]} is {LARGEST[real]:.8g}){note}; "
            "build in double (codegen.precision, --precision) or rescale the model")


def _model_constant_error(spec: ModelSpec, model: SymbolicModel, real: Real,
                          error: CodegenError) -> ModelFileError:
    """The model file's entry whose C (value or Jacobian, after sympy's folding) prints a
    constant beyond the range of ``real``: each entry is printed alone until one fails."""
    rename = {**argument_symbols(model.x, "x"), **argument_symbols(model.u, "u"),
              **argument_symbols(model.v, "v")}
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
            straight_line("check", "", ("x", "u", "v"), exprs, rename, real)
        except CodegenError as exc:
            return ModelFileError(spec.file, key, _range_reason(str(exc), real, note))
    key = huge[0].split(" = ")[0] if huge else "codegen.precision"
    return ModelFileError(spec.file, key, _range_reason(str(error), real))


def workspace_members(spec: ModelSpec, layout: QpLayout, real: Real,
                      backend: Backend = "osqp", mode: str = "slmpc") -> tuple[Member, ...]:
    """The workspace arrays (sizes at least 1: C has no empty arrays)."""
    nx, nu, ny, ng, n = layout.nx, layout.nu, layout.ny, layout.ng, layout.horizon
    # output and constraint blocks: one per lag j (SLMPC, Toeplitz), or one per (step, l < step)
    blocks = n * (n + 1) // 2 if mode == "ltv" else n
    nz = nx + nu
    p_nnz = int(layout.p_pattern().sum())
    a_nnz = int(layout.a_pattern().sum())
    rows: list[tuple[str, int, str]] = [
        ("u_prev", nu, "input applied last (the linearization input)"),
        ("xdot", nx, "F(x, u_prev)"),
        ("jac", max(nx, ny, ng) * nz, "scratch: model Jacobians [J_x, J_u]"),
        ("A_c", nx * nx, "dF/dx, row-major"),
        ("B_c", nx * nu, "dF/du"),
        ("K_c", nx, "F - A_c x - B_c u"),
        ("C_c", ny * nx, "dy/dx"),
        ("D_c", ny * nu, "dy/du"),
        ("y_c", ny, "y - C_c x - D_c u"),
        ("G_c", ng * nx, "dg/dx"),
        ("H_c", ng * nu, "dg/du"),
        ("g_c", ng, "g - G_c x - H_c u"),
        ("A_d", nx * nx, "discrete dynamics"),
        ("B_d", nx * nu, ""),
        ("K_d", nx, ""),
        ("ybl", blocks * ny * nu, "output blocks (see _condense.c)"),
        ("yerr", n * ny, "free output errors y_free - r"),
        ("gbl", blocks * ng * nu, "constraint blocks (see _condense.c)"),
        ("gfree", n * ng, "free constraint functions"),
        ("q", layout.n_var, "QP gradient"),
        ("l", layout.n_con, "QP lower bounds"),
        ("u", layout.n_con, "QP upper bounds"),
        ("du", layout.n_var, "solution: input increments"),
    ]
    if backend == "osqp":
        rows += [("P_x", p_nnz, "QP Hessian, CSC values of its upper triangle"),
                 ("A_x", a_nnz, "QP constraint matrix, CSC values")]
    else:
        rows += [("P_x", layout.n_var**2, "QP Hessian: packed upper triangle from the "
                  "condensing, then the solver's n x n array")]
    if mode == "ltv":
        rows += [("plan_u", n * nu, "LTV: the last solution's inputs u_k .. u_{k+N-1}"),
                 ("xbar", n * nx, "LTV: the intervals' operating states"),
                 ("ubar", n * nu, "LTV: the intervals' operating inputs"),
                 ("gamma", n * nx * nu, "LTV: one block row of d x / d du"),
                 ("xfree", n * nx, "LTV: free response x_{k+1..k+N}"),
                 ("tmp", nx * nu, "LTV: one block")]
    members = [Member(f"{spec.name}_real", name, max(1, size), comment)
               for name, size, comment in rows]
    if mode == "ltv":
        members.append(Member("int", "plan_warm", 1, "LTV: 1 when plan_u holds a plan"))
    if backend == "active_set":
        members.append(Member("int", "active", max(1, layout.n_var),
                              "warm start: the previous active set"))
        members.append(Member("int", "n_active", 1, "its size"))
    return tuple(members)


def emission_context(spec: ModelSpec, model: SymbolicModel, layout: QpLayout,
                     real: Real = "double", backend: Backend | None = None,
                     mode: str | None = None) -> dict[str, object]:
    """Everything the templates print, prepared."""
    p = spec.name
    backend = spec.solver.backend if backend is None else backend
    mode = spec.mpc.mode if mode is None else mode
    members = workspace_members(spec, layout, real, backend, mode)
    bounded = {inp: k for k, inp in enumerate(layout.bounded_inputs)}
    bounds = _bound_lists(spec, layout, real)
    try:
        functions = model_functions(model, real)
    except CodegenError as exc:  # a constant beyond float's range, after sympy's folding
        raise _model_constant_error(spec, model, real, exc) from None
    soft = [spec.constraints[c] for c in layout.soft]
    soft_keys = [f"constraints.{c.name}.soft" for c in soft]
    banner = f"{stamp(spec)} Do not edit: regenerate with slmpcgen build."
    context: dict[str, object] = {
        **linalg_context(p, real, spec.nx + spec.nu + 1),
        "banner": banner, "prefix": p, "PREFIX": p.upper(), "real": real,
        "nx": layout.nx, "nu": layout.nu, "ny": layout.ny, "ng": layout.ng,
        "horizon": layout.horizon, "n_var": layout.n_var, "n_con": layout.n_con,
        "p_nnz": int(layout.p_pattern().sum()), "a_nnz": int(layout.a_pattern().sum()),
        "nz": layout.nx + layout.nu, "naug": layout.nx + layout.nu + 1,
        "ns": len(model.mass_index), "ns_dim": max(1, len(model.mass_index)),
        "nb": len(layout.bounded_inputs), "nb_dim": max(1, len(layout.bounded_inputs)),
        "n_g_rows": layout.n_g_rows, "infty": literal(INFINITY[real], real),
        "n_du": layout.n_du, "n_soft": layout.n_soft, "soft_rows": layout.soft_rows,
        "slack_rows": layout.slack_rows,
        "soft_g": ", ".join(str(c) for c in layout.soft),
        "soft_of": ", ".join(str(layout.soft.index(c)) if c in layout.soft else "-1"
                             for c in range(layout.ng)),
        "soft_linear": ", ".join(_constants(spec, k, [w], real, ["linear"])
                                 for k, w in zip(soft_keys, layout.soft_linear)),
        "soft_quadratic": ", ".join(_constants(spec, k, [w], real, ["quadratic"])
                                    for k, w in zip(soft_keys, layout.soft_quadratic)),
        "soft_names": ", ".join(spec.constraints[c].name for c in layout.soft),
        "sample_time": _constants(spec, "mpc", [layout.sample_time], real, ["sample_time"]),
        "q_weights": _constants(spec, "mpc.output_weights", layout.output_weights, real),
        "r_weights": _constants(spec, "mpc.input_rate_weights", layout.input_rate_weights, real),
        # rounded inward: an input clipped to them never leaves the model file's bounds
        "u_lower": ", ".join(literal(v, real) for v in bounds["u_lower"]),
        "u_upper": ", ".join(literal(v, real) for v in bounds["u_upper"]),
        "bounded_index": ", ".join(str(bounded.get(i, -1)) for i in range(layout.nu)),
        "g_lower": ", ".join(literal(v, real) for v in bounds["g_lower"]),
        "g_upper": ", ".join(literal(v, real) for v in bounds["g_upper"]),
        "g_names": ", ".join(c.name for c in spec.constraints),
        "mass_rows": ", ".join(str(i) for i in model.mass_index),
        "mass_names": ", ".join(spec.states[i] for i in model.mass_index),
        "members": members,
        "functions": functions,
        "legend": legend(model),
        "backend": backend,
        "mode": mode, "ltv": mode == "ltv",
        "n_blocks": layout.horizon * (layout.horizon + 1) // 2 if mode == "ltv"
        else layout.horizon,
        "backend_includes": (f"{p}_qp_dense.h",) if backend == "active_set" else (),
        "opaque_fields": ((f"{p}_qp_work", "qp", "the active-set solver's work"),)
        if backend == "active_set" else (),
        "scratch": scratch_groups(spec, layout, real),
        "bounded_inputs": ", ".join(str(i) for i in layout.bounded_inputs) or "0",
        "max_iter": spec.solver.max_iter,
        "our_sources": tuple(s.format(p=p) for s in our_sources(backend)),
        "osqp_sources": tuple((s.format(p=p), flags) for s, flags in osqp_sources(real))
        if backend == "osqp" else (),
        # CMake lists are ;-separated: one option per element
        "osqp_cmake_flags": tuple((s.format(p=p), ";".join(flags.split()))
                                  for s, flags in osqp_sources(real) if flags)
        if backend == "osqp" else (),
    }
    x0, u0 = initial_conditions(spec)
    y0 = NumericModel(model).outputs(x0, u0)
    context["example_x0"] = _constants(spec, "simulation.initial_state", x0, real)
    context["example_u0"] = _constants(spec, "simulation.initial_input", u0, real)
    context["example_r"] = _constants(spec, "outputs", y0, real, spec.output_names)
    return context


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
             backend: Backend | None = None, mode: str | None = None) -> Generated:
    """Write the generated controller of ``spec`` into ``folder``.

    Everything is rendered into a staging folder beside ``folder``, then installed by
    :func:`slmpcgen.codegen.output.install`: ``folder`` must not exist, be empty or carry the
    manifest
    of an earlier build, and no file of the user's is replaced or removed (an
    :class:`OutputError` otherwise, before anything is changed). ``real``, ``backend`` and
    ``mode`` override the model file's ``codegen.precision``, ``solver.backend`` and
    ``mpc.mode``.
    """
    start = time.perf_counter()
    backend = spec.solver.backend if backend is None else backend
    real = spec.codegen.real if real is None else real
    mode = spec.mpc.mode if mode is None else mode
    if backend == "osqp" and (symbol := name_clash(spec.name)) is not None:
        raise ModelFileError(spec.file, "name", clash_reason(spec.name, symbol))
    check_target(folder)  # refuse a folder that is not ours before the work
    model = build_symbolic(spec)
    layout = make_layout(spec)
    context = emission_context(spec, model, layout, real, backend, mode)
    solver_bytes = 0
    with staging_folder(folder) as stage:
        names: list[str] = []
        try:
            for template, out in (*OUTPUT_FILES, *BACKEND_FILES[backend]):
                name = out.format(p=spec.name)
                template = FORMULATIONS[mode] if template == FORMULATIONS["slmpc"] else template
                own = {**context, **qp_dense_context(spec.name, real,
                                                     layout.n_var, layout.n_con)} \
                    if template in QP_DENSE_FILES else context
                (stage / name).write_text(render(template, own), encoding="utf-8")
                names.append(name)
        except OSError as exc:
            raise OutputError(f"{stage}: cannot write ({exc.strerror})") from None
        if backend == "osqp":
            solver_files, solver_bytes = generate_osqp(spec, model, layout, stage / "osqp",
                                                       real)
            names += [p.relative_to(stage).as_posix() for p in solver_files]
        installed = install(stage, folder, names)
    return Generated(folder, installed.files,
                     workspace_bytes(spec, layout, real, backend, mode), solver_bytes,
                     time.perf_counter() - start, installed.removed)


def scratch_groups(spec: ModelSpec, layout: QpLayout,
                   real: Real) -> tuple[tuple[str, tuple[Member, ...]], ...]:
    """Arrays only one stage uses: they share memory (a union) with the solver's work."""
    nx, nu, n = layout.nx, layout.nu, layout.horizon
    naug = nx + nu + 1
    t = f"{spec.name}_real"
    return (
        ("discretize", (Member(t, "aug", naug * naug, "[[A_c, B_c, K_c], [0, 0, 0]] Ts"),
                        Member(t, "expm", naug * naug, "its exponential"),
                        Member(t, "expm_work", 7 * naug * naug, "expm work array"))),
        ("condense", (Member(t, "gamma", n * nx * nu, "step responses Gamma_j, j = 0..N-1"),
                      Member(t, "xfree", n * nx, "free response x_{k+1..k+N}"))),
    )


def workspace_bytes(spec: ModelSpec, layout: QpLayout, real: Real, backend: Backend,
                    mode: str = "slmpc") -> int:
    """sizeof the workspace struct: its arrays, two ints and the scratch union (the largest of
    the stage scratch groups and the active-set solver's work struct)."""
    real_bytes = 8 if real == "double" else 4

    def size(members: tuple[Member, ...]) -> int:
        return sum(m.size * (4 if m.ctype == "int" else real_bytes) for m in members)

    scratch = [size(fields) for _, fields in scratch_groups(spec, layout, real)]
    if backend == "active_set":
        scratch.append(qp_work_bytes(layout.n_var, layout.n_con, real_bytes))
    total = size(workspace_members(spec, layout, real, backend, mode)) + 2 * 4 + max(scratch)
    return -(-total // real_bytes) * real_bytes  # padded to its alignment (a real's)


_BACKEND_MACRO = re.compile(r"#define (\w+)_BACKEND_(\w+) 1")


def _header(folder: Path, prefix: str) -> tuple[Path, str]:
    """A generated folder's header and its text (what it was built with is declared there)."""
    header = folder / f"{prefix}.h"
    raw = read_limited(header, MAX_GENERATED_FILE_BYTES, "a file of a generated folder",
                       lambda reason: OutputError(f"{escaped(header)}: {reason}"))
    return header, raw.decode("utf-8", errors="replace")


def folder_backend(folder: Path, prefix: str) -> Backend:
    """The solver backend a generated folder was built with (declared in its header)."""
    header, text = _header(folder, prefix)
    for name, value in _BACKEND_MACRO.findall(text):
        if name == prefix.upper() and value.lower() in BACKEND_FILES:
            return cast(Backend, value.lower())
    raise OutputError(f"{header}: no known solver backend is declared")


_LTV_MACRO = re.compile(r"#define (\w+)_LTV ([01])\b")


def folder_mode(folder: Path, prefix: str) -> str:
    """The mode (``slmpc`` or ``ltv``) a generated folder was built with."""
    _, text = _header(folder, prefix)
    for name, value in _LTV_MACRO.findall(text):
        if name == prefix.upper():
            return "ltv" if value == "1" else "slmpc"
    return "slmpc"


_REAL_TYPEDEF = re.compile(r"^typedef (double|float) (\w+)_real;", re.M)


def folder_real(folder: Path, prefix: str) -> Real:
    """The floating type a generated folder was built with (its header's ``<prefix>_real``)."""
    header, text = _header(folder, prefix)
    for ctype, name in _REAL_TYPEDEF.findall(text):
        if name == prefix:
            return cast(Real, ctype)
    raise OutputError(f"{header}: no {prefix}_real typedef")


def folder_sources(folder: Path, prefix: str) -> tuple[tuple[Path, str], ...]:
    """Every C source of a generated folder with its extra flags (OSQP's silencers, and in the
    float build ``-fsingle-precision-constant`` for OSQP's double literals)."""
    backend = folder_backend(folder, prefix)
    ours = tuple((folder / s.format(p=prefix), "") for s in our_sources(backend))
    if backend != "osqp":
        return ours
    return ours + tuple((folder / s.format(p=prefix), f)
                        for s, f in osqp_sources(folder_real(folder, prefix)))


def folder_digest(folder: Path) -> str:
    """SHA-256 over every file's relative path and bytes (to compare two generations)."""
    digest = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(folder)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def qp_work_bytes(n: int, m: int, real_bytes: int) -> int:
    """sizeof of the active-set solver's work struct (see qp_dense.h), padding included."""
    reals = n * (n + 1) // 2 + 6 * n + 2 * max(m, 1)
    size = reals * real_bytes + (2 * n + 1) * 4 + max(m, 1)
    return -(-size // real_bytes) * real_bytes
