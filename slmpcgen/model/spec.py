"""Model file -> validated :class:`ModelSpec` (plain data, no sympy yet).

Every check a model file can fail lives here, and every failure is a :class:`ModelFileError`
naming the file, the key path and the reason. Later stages may assume a spec is consistent:
names are unique C identifiers, every expression refers only to names declared before it,
dimensions agree and bounds are ordered.
"""

from __future__ import annotations

import hashlib
import keyword
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, cast

from slmpcgen.codegen.creal import PRECISIONS, Real
from slmpcgen.errors import ExpressionError, ModelFileError, quoted, value_kind
from slmpcgen.limits import LIMITS, TreeSize, mib, tree_size
from slmpcgen.model import expr as ex
from slmpcgen.model.plant import PlantSpec, read_plant
from slmpcgen.model.units import (
    DEFAULT_TIME_UNIT,
    TIME_KEY,
    UnitError,
    Units,
    check_unit,
    conversion,
)
from slmpcgen.model.yamlio import parse_yaml, read_model_file

C_KEYWORDS = frozenset([
    "auto", "break", "case", "char", "const", "continue", "default", "do", "double", "else",
    "enum", "extern", "float", "for", "goto", "if", "inline", "int", "long", "register",
    "restrict", "return", "short", "signed", "sizeof", "static", "struct", "switch", "typedef",
    "union", "unsigned", "void", "volatile", "while", "_Bool", "_Complex", "_Imaginary",
    "_Alignas", "_Alignof", "_Atomic", "_Generic", "_Noreturn", "_Static_assert",
    "_Thread_local", "bool", "true", "false", "NULL",
])

#: Names the generated C and the expression language use themselves.
RESERVED = frozenset(
    set(ex.FUNCTIONS) | set(ex.CONSTANTS) | {
        # the C math library and what the generated code calls
        "fabs", "pow", "exp2", "log2", "log10", "floor", "ceil", "fmod", "fmin", "fmax",
        "hypot", "cbrt", "sinf", "cosf", "tanf", "expf", "logf", "sqrtf", "fabsf", "powf",
        "asinf", "acosf", "atanf", "atan2f", "sinhf", "coshf", "tanhf", "main", "abs",
        "errno", "INFINITY", "NAN", "isnan", "isinf", "isfinite", "HUGE_VAL",
        # the generated code's own identifiers all start with "slmpc" (refused below)
    })
#: The C99 library's headers: a model named like one would put <name>.h on the include path
#: in its place (a backend's vendor headers are its own: SolverBackend.headers).
HEADER_NAMES = frozenset({
    "assert", "complex", "ctype", "errno", "fenv", "float", "inttypes", "iso646", "limits",
    "locale", "math", "setjmp", "signal", "stdarg", "stdbool", "stddef", "stdint", "stdio",
    "stdlib", "string", "tgmath", "time", "wchar", "wctype",
})
_IDENT = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
MAX_IDENT = 63
MAX_HORIZON = LIMITS.horizon
MAX_DIMENSION = LIMITS.states

TOP_KEYS = ("name", "description", "parameters", "states", "inputs", "definitions", "dynamics",
            "mass_matrix", "outputs", "constraints", "input_bounds", "mpc", "solver",
            "codegen", "simulation", "units", "display", "plant")
REQUIRED_TOP = ("name", "states", "inputs", "dynamics", "outputs", "mpc")
MPC_KEYS = ("sample_time", "horizon", "output_weights", "input_rate_weights")
MPC_OPTIONAL_KEYS = ("mode", "formulation", "terminal", "terminal_weights", "input_weights",
                     "scaling", "sqp_iterations", "sqp_tolerance", "integrator", "rk4_steps")
#: ``mpc.sqp_iterations``: the bound on the SQP iterations of one step (mode sqp).
MAX_SQP_ITERATIONS = 50
#: How modes ltv and sqp discretize each interval of the horizon at its operating point: the
#: exact zero-order hold of the interval's linearization (the matrix exponential, as the paper
#: does once), or ``mpc.rk4_steps`` explicit RK4 steps of the nonlinear model with their
#: sensitivities (slmpcgen/formulations/integrators.py).
Integrator = Literal["exact", "rk4"]
INTEGRATORS: tuple[Integrator, ...] = ("exact", "rk4")
#: ``mpc.rk4_steps``: RK4 steps per sample interval.
MAX_RK4_STEPS = 100
#: ``mpc.scaling`` factors lie in this range: their squares scale the QP's Hessian, and must stay
#: far inside float's range (3e38) whatever the weights.
SCALE_RANGE = (1e-9, 1e9)
#: How the horizon is linearized: once at the measured state (the paper's SLMPC) or at every
#: interval along the shifted previous plan (slmpcgen/formulations/condensed_ltv.py).
#: Or as ltv, then iterated: Gauss-Newton SQP along the current plan (mode sqp).
Mode = Literal["slmpc", "ltv", "sqp"]
#: ``mpc.formulation``: the dense QP in increments, or the stage-wise one.
FormulationKind = Literal["condensed", "sparse"]
FORMULATION_KINDS: tuple[FormulationKind, ...] = ("condensed", "sparse")
MODES: tuple[Mode, ...] = ("slmpc", "ltv", "sqp")
#: ``mpc.terminal``: the LQR cost-to-go of the linearization at the simulation's initial state,
#: designed when the controller is built (slmpcgen/formulations/terminal.py). ``lqr`` is
#: written as a synonym; ``none`` (the default) adds no terminal cost.
Terminal = Literal["lqr_at_build"]
TERMINAL_NAMES: dict[str, Terminal | None] = {"none": None, "lqr": "lqr_at_build",
                                               "lqr_at_build": "lqr_at_build"}
#: What a constraint bounds: a state, a definition or an output.
ConstraintKind = Literal["state", "definition", "output"]
#: The model file's ``codegen.precision`` (the C type of each: :data:`PRECISIONS`).
Precision = Literal["double", "float32"]
SOLVER_KEYS = ("backend", "max_iter", "eps_abs", "eps_rel", "warm_start")
CODEGEN_KEYS = ("precision", "runtime")
#: What ``codegen.runtime`` may make changeable after ``<name>_init`` (setters in the C).
RUNTIME_DATA = ("weights", "bounds")
SOFT_CONSTRAINT_KEYS = ("bounds", "soft")
#: A parameter written as a mapping.
PARAMETER_KEYS = ("value", "runtime", "range")
#: An output written as a mapping: its expression and whether the controller tracks it.
OUTPUT_KEYS = ("expression", "track")
SOFT_KEYS = ("linear", "quadratic")
#: A QP solver backend's name (``solver.backend``): one registered in
#: :data:`slmpcgen.backends.registry.BACKENDS`, checked when the model file is read.
Backend = str
DEFAULT_BACKEND: Backend = "active_set"
SIMULATION_KEYS = ("initial_state", "initial_input")
MASS_KEYS = ("states", "matrix")


@dataclass(frozen=True)
class Bound:
    """A closed interval; ``None`` on a side means unbounded on that side."""

    lower: float | None
    upper: float | None


@dataclass(frozen=True)
class MassMatrix:
    """``M(x, u) * d/dt[states] = dynamics[states]`` for the listed states."""

    states: tuple[str, ...]
    matrix: tuple[tuple[ex.Expr, ...], ...]


@dataclass(frozen=True)
class SoftPenalty:
    """Exact-penalty weights of a soft constraint: its largest violation s >= 0 over the
    horizon costs ``linear * s + quadratic / 2 * s^2`` (exact, i.e. no violation when the hard
    problem is feasible, once ``linear`` exceeds the constraint's multipliers)."""

    linear: float
    quadratic: float


@dataclass(frozen=True)
class Constraint:
    """A bound on a state, a definition or an output over the predicted horizon."""

    name: str
    kind: ConstraintKind
    bound: Bound
    soft: SoftPenalty | None = None  # None: a hard constraint


@dataclass(frozen=True)
class Scaling:
    """``mpc.scaling``: the typical magnitude of each state and input (1 where not written).
    The QP's variables are the physical ones divided by them; the API stays physical."""

    states: tuple[float, ...]
    inputs: tuple[float, ...]


@dataclass(frozen=True)
class MpcSettings:
    """Sampling, horizon and the diagonal weights of the cost."""

    sample_time: float
    horizon: int
    output_weights: tuple[float, ...]
    input_rate_weights: tuple[float, ...]
    mode: Mode = "slmpc"
    #: Added to ``output_weights`` on the outputs at ``k+N`` (None: not written, no term).
    terminal_weights: tuple[float, ...] | None = None
    #: On ``u_{k+i} - u_ref`` at ``i = 0..N-1`` (None: not written, and ``r`` holds outputs only).
    input_weights: tuple[float, ...] | None = None
    #: The QP's formulation: condensed (states eliminated) or sparse (stage-wise).
    formulation: FormulationKind = "condensed"
    #: ``mpc.terminal``: None (not written or ``none``), or the LQR terminal cost.
    terminal: Terminal | None = None
    #: ``mpc.scaling`` (None: not written, the QP in physical units).
    scaling: Scaling | None = None
    #: Mode sqp: at most this many SQP iterations per step, and the early stop on the largest
    #: change of a planned input relative to ``1 + |u|`` (slmpcgen/formulations/condensed_sqp.py).
    sqp_iterations: int = 1
    sqp_tolerance: float = 1e-8
    #: Modes ltv and sqp: how an interval is discretized at its operating point, and the RK4
    #: steps per interval with ``rk4``.
    integrator: Integrator = "exact"
    rk4_steps: int = 1
    #: ``mpc.formulation: auto`` (the default) with no ``solver.backend``: the formulation is
    #: chosen when the controller is built (slmpcgen/formulations/choice.py), ``formulation``
    #: and the backend are the condensed defaults until then.
    auto_formulation: bool = False


@dataclass(frozen=True)
class SolverSettings:
    """QP solver: the generated backend, and its limits (eps: OSQP's meaning)."""

    backend: Backend = DEFAULT_BACKEND
    max_iter: int = 4000
    eps_abs: float = 1.0e-5
    eps_rel: float = 1.0e-5
    #: Backend ipm in mode slmpc: each solve starts from the last one's solution shifted by one
    #: stage (False: every solve starts cold, so the worst step is like the typical one).
    warm_start: bool = True


@dataclass(frozen=True)
class CodegenSettings:
    """What the generated C looks like: its floating type (``double`` or ``float32``)."""

    precision: Precision = "double"
    #: Data the C keeps in the workspace with setters: ``weights``, ``bounds`` (RUNTIME_DATA).
    runtime: tuple[str, ...] = ()

    @property
    def real(self) -> Real:
        """The C type of the precision."""
        return PRECISIONS[self.precision]


@dataclass(frozen=True)
class RuntimeParameter:
    """A parameter the C takes at run time: its default and the range validate samples."""

    name: str
    value: float
    lower: float
    upper: float


@dataclass(frozen=True)
class SimulationSettings:
    """Defaults for ``slmpcgen simulate``; expressions may use parameters only."""

    initial_state: tuple[ex.Expr, ...]
    initial_input: tuple[ex.Expr, ...]


@dataclass(frozen=True)
class ModelSpec:
    """A validated model file."""

    file: str
    sha256: str
    name: str
    description: str
    parameters: tuple[tuple[str, float], ...]
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    definitions: tuple[tuple[str, ex.Expr], ...]
    dynamics: tuple[ex.Expr, ...]  # in the order of ``states``
    mass_matrix: MassMatrix | None
    outputs: tuple[tuple[str, ex.Expr], ...]  # the tracked ones: weights, r columns, C's y
    constraints: tuple[Constraint, ...]
    input_bounds: tuple[Bound, ...]  # one per input, in the order of ``inputs``
    mpc: MpcSettings
    solver: SolverSettings
    simulation: SimulationSettings
    codegen: CodegenSettings = CodegenSettings()
    #: Outputs written with ``track: false``: no weight, no reference column, not in the C's
    #: outputs; they exist to be constrained.
    untracked: tuple[tuple[str, ex.Expr], ...] = ()
    #: Parameters written ``{value: .., runtime: true}``: workspace entries of the C, set by
    #: ``<name>_set_parameters``; their values in ``parameters`` are the defaults.
    runtime_parameters: tuple[RuntimeParameter, ...] = ()
    #: ``units`` and ``display``: labels and the tables' and figures' conversions.
    units: Units = field(default_factory=Units)
    #: The ``plant`` section (slmpcgen/model/plant.py); ``None``: the model itself, measured
    #: exactly, with no delay.
    plant: PlantSpec | None = None

    def output_expression(self, name: str) -> ex.Expr:
        """The expression of an output, tracked or not."""
        return dict((*self.outputs, *self.untracked))[name]

    @property
    def nx(self) -> int:
        return len(self.states)

    @property
    def nu(self) -> int:
        return len(self.inputs)

    @property
    def ny(self) -> int:
        return len(self.outputs)

    @property
    def output_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.outputs)

    @property
    def bounded_inputs(self) -> tuple[int, ...]:
        """Indices of inputs with at least one finite bound (they get QP rows)."""
        return tuple(i for i, b in enumerate(self.input_bounds)
                     if b.lower is not None or b.upper is not None)


def load_spec(path: str | Path) -> ModelSpec:
    """Read and validate a model file.

    Raises
    ------
    ModelFileError
        On any problem, naming the file, the key and the reason.
    """
    display = str(path)
    raw_path = Path(path)
    raw = read_model_file(raw_path, display)  # read once: what is parsed is what is hashed
    data = parse_yaml(raw, display)
    digest = hashlib.sha256(raw).hexdigest()
    return _Validator(display).spec(data, digest)


class _Validator:
    """Walks the parsed YAML once; each method validates one section."""

    def __init__(self, file: str) -> None:
        self.file = file
        self.prefix = ""
        #: Expanded size (:func:`expr.expanded_size`) of each definition read so far.
        self.expanded: dict[str, int] = {}
        #: Expanded size and occurrences of states and inputs of each definition read so far.
        self.sizes: dict[str, TreeSize] = {}
        self.variables: frozenset[str] = frozenset()

    def fail(self, key: str, reason: str) -> ModelFileError:
        return ModelFileError(self.file, key, reason)

    # -- generic value checks -----------------------------------------------------------------

    def mapping(self, value: Any, key: str) -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            raise self.fail(key, f"expected a mapping, got {value_kind(value)}")
        return value

    def sequence(self, value: Any, key: str) -> Sequence[Any]:
        if not isinstance(value, list):
            raise self.fail(key, f"expected a list, got {value_kind(value)}")
        return value

    def keys(self, value: Mapping[str, Any], key: str, allowed: Sequence[str],
             required: Sequence[str] = ()) -> None:
        for k in value:
            if k not in allowed:
                where = f"{key}.{k}" if key else str(k)
                raise self.fail(where, f"unknown key (allowed: {', '.join(allowed)})")
        for k in required:
            if k not in value:
                raise self.fail(f"{key}.{k}" if key else k, "required key is missing")

    def number(self, value: Any, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(key, f"expected a number, got {value_kind(value)}")
        try:
            result = float(value)
        except OverflowError:  # an int beyond the double range
            raise self.fail(key, "expected a finite number, got an integer too large "
                            "for a double") from None
        if not math.isfinite(result):
            raise self.fail(key, f"expected a finite number, got {value!r}")
        return result

    def integer(self, value: Any, key: str, low: int, high: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(key, f"expected an integer, got {value_kind(value)}")
        if not low <= value <= high:
            raise self.fail(key, f"expected an integer in [{low}, {high}], got {value}")
        return value

    def positive(self, value: Any, key: str) -> float:
        result = self.number(value, key)
        if result <= 0.0:
            raise self.fail(key, f"expected a positive number, got {value!r}")
        return result

    def identifier(self, value: Any, key: str) -> str:
        if not isinstance(value, str):
            raise self.fail(key, f"expected a name, got {value_kind(value)}")
        if not value.isascii():
            bad = next(c for c in value if not c.isascii())
            raise self.fail(key, f"name {value!r} has the non-ASCII character {bad!r} "
                            f"(U+{ord(bad):04X}); names must be ASCII C identifiers")
        if not _IDENT.match(value):
            raise self.fail(key, f"{value!r} is not a C identifier (a letter, then letters, "
                            "digits or _)")
        if len(value) > MAX_IDENT:
            raise self.fail(key, f"name {value!r} is longer than {MAX_IDENT} characters")
        if value in C_KEYWORDS:
            raise self.fail(key, f"{value!r} is a C keyword")
        if value in RESERVED or keyword.iskeyword(value):
            raise self.fail(key, f"{value!r} is reserved by slmpcgen")
        if value.lower().startswith("slmpc"):
            raise self.fail(key, f"{value!r}: names starting with 'slmpc' are reserved")
        if self.prefix and value.lower().startswith(self.prefix + "_"):
            raise self.fail(key, f"{value!r}: names starting with the model name "
                            f"'{self.prefix}_' are reserved for the generated C")
        return value

    def expression(self, value: Any, key: str, allowed: frozenset[str],
                   what: str) -> ex.Expr:
        try:
            tree = ex.parse(value)
        except ExpressionError as exc:
            raise self.fail(key, str(exc)) from None
        unknown = sorted(ex.names(tree) - allowed - ex.CONSTANTS)
        if unknown:
            raise self.fail(key, f"undeclared name {unknown[0]!r} (an expression here may use "
                            f"{what})")
        if ex.expanded_size(tree, self.expanded) > ex.MAX_EXPANDED_NODES:
            raise self.fail(key, f"expression has more than {ex.MAX_EXPANDED_NODES} terms once "
                            "the definitions it uses are substituted")
        return tree

    def bound(self, value: Any, key: str) -> Bound:
        seq = self.sequence(value, key)
        if len(seq) != 2:
            raise self.fail(key, f"expected [min, max], got a list of {len(seq)}")
        lower = None if seq[0] is None else self.number(seq[0], f"{key}[0]")
        upper = None if seq[1] is None else self.number(seq[1], f"{key}[1]")
        if lower is None and upper is None:
            raise self.fail(key, "both sides are null: remove the entry instead")
        if lower is not None and upper is not None and lower > upper:
            raise self.fail(key, f"min {lower!r} is greater than max {upper!r}")
        return Bound(lower, upper)

    def names_list(self, value: Any, key: str, taken: dict[str, str], what: str) -> tuple[str, ...]:
        seq = self.sequence(value, key)
        if not seq:
            raise self.fail(key, f"at least one {what} is required")
        if len(seq) > MAX_DIMENSION:
            raise self.fail(key, f"more than {MAX_DIMENSION} {what}s")
        out = []
        for i, item in enumerate(seq):
            name = self.identifier(item, f"{key}[{i}]")
            self.claim(name, f"{key}[{i}]", taken, what)
            out.append(name)
        return tuple(out)

    def claim(self, name: str, key: str, taken: dict[str, str], what: str) -> None:
        if name in taken:
            raise self.fail(key, f"{name!r} is already declared as {_a(taken[name])}")
        taken[name] = what

    def file_name_clash(self, name: str) -> None:
        """Refuse a model name that would give two files of its generated folder one name
        (``example_main``: its ``.c`` is the example's), for any backend and mode; the names
        are :func:`slmpcgen.codegen.emit.output_file_names`', compared case folded."""
        from slmpcgen.backends.registry import BACKENDS  # backends import this module
        from slmpcgen.codegen.emit import output_file_names  # emit imports this module

        for backend in BACKENDS:
            seen: dict[str, str] = {}
            for file in output_file_names(name, backend):
                if file.casefold() in seen:
                    raise self.fail("name", f"{name!r} would give two files of the generated "
                                    f"folder the name {file} (backend {backend}): choose "
                                    "another name")
                seen[file.casefold()] = file

    def backend_refusal(self, spec: ModelSpec) -> None:
        """Refuse a model its backend cannot serve (backend ``osqp``: a name whose C symbols
        ``<name>_*`` look like one of OSQP's functions, ``c``: ``c_strcpy``); emit checks an
        overriding ``--backend`` the same way, before writing anything."""
        from slmpcgen.backends.registry import backend_for  # backends import this module
        from slmpcgen.formulations.layout import make_layout  # layout imports this module

        chosen = backend_for(spec.solver.backend, spec.mpc.formulation)
        refusal = chosen.refuse(spec, make_layout(spec, sizes_only=True))
        if refusal is not None:
            raise self.fail(*refusal)

    # -- sections -------------------------------------------------------------------------------

    def spec(self, data: Any, digest: str) -> ModelSpec:
        if data is None:
            raise self.fail("", "file is empty")
        top = self.mapping(data, "")
        self.keys(top, "", TOP_KEYS, REQUIRED_TOP)
        name = self.identifier(top["name"], "name")
        if name != name.lower():
            raise self.fail("name", f"{name!r} must be lowercase (it becomes the C prefix)")
        from slmpcgen.backends.registry import BACKENDS  # backends import this module

        shadowed = [b.name for b in BACKENDS.values() if name in b.headers]
        if name in HEADER_NAMES or shadowed:
            whose = "the C library" if name in HEADER_NAMES else f"backend {shadowed[0]}"
            raise self.fail("name", f"{name!r} would make the generated header {name}.h, which "
                            f"shadows a header of {whose}: choose another name")
        self.file_name_clash(name)
        self.prefix = name
        description = top.get("description", "")
        if description is None:
            description = ""
        if not isinstance(description, str):
            raise self.fail("description", f"expected text, got {value_kind(description)}")
        if len(description) > 10_000:
            raise self.fail("description", "longer than 10000 characters")

        taken: dict[str, str] = {}
        parameters, runtime_parameters = self.parameters(top.get("parameters"), taken)
        states = self.names_list(top["states"], "states", taken, "state")
        inputs = self.names_list(top["inputs"], "inputs", taken, "input")
        self.variables = frozenset(states) | frozenset(inputs)
        definitions = self.definitions(top.get("definitions"), taken)
        symbols = frozenset(taken)
        what = "parameters, states, inputs and definitions"
        dynamics = self.dynamics(top["dynamics"], states, symbols, what)
        mass = self.mass_matrix(top.get("mass_matrix"), states, symbols, what)
        outputs, untracked = self.outputs(top["outputs"], symbols, taken, what)
        constraints = self.constraints(top.get("constraints"), states,
                                       {n for n, _ in definitions}, (*outputs, *untracked))
        input_bounds = self.input_bounds(top.get("input_bounds"), inputs)
        mpc = self.mpc(top["mpc"], len(outputs), len(inputs), bool(untracked))
        if isinstance(top["mpc"], Mapping) and top["mpc"].get("scaling") is not None:
            mpc = replace(mpc, scaling=self.scaling(top["mpc"]["scaling"], states, inputs))
        solver = self.solver(top.get("solver"), mpc.formulation, not mpc.auto_formulation)
        backend_written = isinstance(top.get("solver"), dict) and "backend" in top["solver"]
        if mpc.auto_formulation and backend_written:  # the backend's kind of QP decides
            from slmpcgen.backends.registry import kinds  # backends import this module

            mpc = replace(mpc, formulation=kinds(solver.backend)[0], auto_formulation=False)

        codegen = self.codegen(top.get("codegen"))
        if mpc.terminal is not None and "weights" in codegen.runtime:
            raise self.fail("mpc.terminal", "the LQR terminal cost is designed at build time "
                            "from the model file's weights, so it cannot follow weights set at "
                            "run time (codegen.runtime: weights): drop one of the two")
        simulation = self.simulation(top.get("simulation"), len(states), len(inputs),
                                     parameters)
        plant = read_plant(top.get("plant"), self.file, dict(parameters), states, inputs)
        spec = ModelSpec(
            file=self.file, sha256=digest, name=name, description=description,
            parameters=parameters, states=states, inputs=inputs, definitions=definitions,
            dynamics=dynamics, mass_matrix=mass, outputs=outputs, constraints=constraints,
            input_bounds=input_bounds, mpc=mpc, solver=solver, simulation=simulation,
            codegen=codegen, untracked=untracked, runtime_parameters=runtime_parameters,
            units=self.units(top.get("units"), top.get("display"),
                             {**taken, **{n: "output" for n, _ in (*outputs, *untracked)}}),
            plant=plant)
        self.model_size(spec)
        self.qp_size(spec)
        self.backend_refusal(spec)
        return spec

    # -- size bounds (slmpcgen/limits.py), from the sizes alone: before any heavy work ---------

    def model_size(self, spec: ModelSpec) -> None:
        """The symbolic stage's size: nodes and Jacobian work of every expression it
        differentiates, and the number of Jacobian entries printed."""
        entries: list[tuple[str, ex.Expr]] = [
            (f"dynamics.{s}", t) for s, t in zip(spec.states, spec.dynamics)]
        entries += [(f"outputs.{n}", t) for n, t in spec.outputs]
        definitions, outputs = dict(spec.definitions), dict((*spec.outputs, *spec.untracked))
        for c in spec.constraints:
            tree = definitions.get(c.name) if c.kind == "definition" else \
                outputs.get(c.name) if c.kind == "output" else None
            if tree is not None:
                entries.append((f"constraints.{c.name}", tree))
        ns = 0
        if spec.mass_matrix is not None:
            ns = len(spec.mass_matrix.states)
            entries += [(f"mass_matrix.matrix[{i}][{j}]", e)
                        for i, row in enumerate(spec.mass_matrix.matrix)
                        for j, e in enumerate(row)]
        sizes = [(key, tree_size(t, self.sizes, self.variables)) for key, t in entries]
        nodes = sum(size.nodes for _, size in sizes)
        if nodes > LIMITS.total_nodes:
            key, size = max(sizes, key=lambda item: item[1].nodes)
            raise self.fail(key, f"the model's expressions have {nodes} nodes together once "
                            f"the definitions are substituted, more than the bound "
                            f"{LIMITS.total_nodes} (this one has {size.nodes})")
        work = sum(size.jacobian_work for _, size in sizes)
        if work > LIMITS.jacobian_work:
            key, size = max(sizes, key=lambda item: item[1].jacobian_work)
            raise self.fail(key, f"the Jacobians' work estimate is {work} nodes (the "
                            "expressions' and, by the chain rule, their derivatives'), more "
                            f"than the bound {LIMITS.jacobian_work} (this expression: "
                            f"{size.jacobian_work}, {size.nodes} nodes itself)")
        rows = spec.nx + spec.ny + len(spec.constraints) + ns
        jacobian = rows * (spec.nx + spec.nu)
        if jacobian > LIMITS.jacobian_entries:
            raise self.fail("inputs" if spec.nu > spec.nx else "states",
                            f"the Jacobians would have {jacobian} entries ({rows} rows of "
                            f"dynamics, outputs, constraints and mass matrix x {spec.nx} states "
                            f"+ {spec.nu} inputs), more than the bound "
                            f"{LIMITS.jacobian_entries}")

    def qp_size(self, spec: ModelSpec) -> None:
        """The condensed QP's dense arrays, then the generated workspace (largest over the
        backends and modes), from the sizes: before anything allocates them."""
        from slmpcgen.backends.registry import every_backend  # backends import this module
        from slmpcgen.codegen.emit import workspace_bytes  # emit imports this module
        from slmpcgen.formulations.layout import make_layout  # layout imports this module

        layout = make_layout(spec, sizes_only=True)
        n, m = layout.n_var, layout.n_con
        dense = 8 * (n * n + m * n)
        if dense > LIMITS.qp_dense_bytes:
            raise self.fail("mpc.horizon", f"the condensed QP's dense arrays would need "
                            f"{mib(dense)} (8 (n_var^2 + n_con n_var) bytes, n_var = {n} "
                            f"variables = horizon {spec.mpc.horizon} x {spec.nu} inputs"
                            f"{' + soft slacks' if layout.n_soft else ''}, n_con = {m} rows), "
                            f"more than the bound {mib(LIMITS.qp_dense_bytes)}: shorten the "
                            "horizon or use fewer inputs or constraints")
        from slmpcgen.formulations.registry import has_formulation  # imports this module

        workspace = max(workspace_bytes(spec, layout, "double", backend, mode)
                        for backend in every_backend() for mode in MODES
                        if has_formulation(mode, backend.serves))
        if workspace > LIMITS.workspace_bytes:
            raise self.fail("mpc.horizon", f"the generated workspace would need "
                            f"{mib(workspace)} of static RAM (in double, the largest over "
                            f"the backends and modes), more than the bound "
                            f"{mib(LIMITS.workspace_bytes)}: shorten the horizon or use fewer "
                            "states, inputs, outputs or constraints")

    def parameters(self, value: Any, taken: dict[str, str]
                   ) -> tuple[tuple[tuple[str, float], ...], tuple[RuntimeParameter, ...]]:
        """Every parameter's (name, value), and those written ``{value: .., runtime: true}``
        with the range validate samples them in (``range``, default the value +-20 %)."""
        if value is None:
            return (), ()
        section = self.mapping(value, "parameters")
        out, runtime = [], []
        for key, raw in section.items():
            where = f"parameters.{key}"
            name = self.identifier(key, where)
            self.claim(name, where, taken, "parameter")
            if not isinstance(raw, Mapping):
                out.append((name, self.number(raw, where)))
                continue
            self.keys(raw, where, PARAMETER_KEYS, ("value",))
            number = self.number(raw["value"], f"{where}.value")
            out.append((name, number))
            flag = raw.get("runtime", False)
            if not isinstance(flag, bool):
                raise self.fail(f"{where}.runtime",
                                f"expected true or false, got {value_kind(flag)}")
            if "range" in raw and not flag:
                raise self.fail(f"{where}.range", "only a runtime parameter has a range (add "
                                "runtime: true)")
            if not flag:
                continue
            if "range" in raw:
                bound = self.bound(raw["range"], f"{where}.range")
                if bound.lower is None or bound.upper is None:
                    raise self.fail(f"{where}.range", "both ends are needed")
                low, high = bound.lower, bound.upper
                if not low <= number <= high:
                    raise self.fail(f"{where}.range", f"the value {number!r} is outside "
                                    f"[{low!r}, {high!r}]")
            else:
                low, high = sorted((0.8 * number, 1.2 * number))
            runtime.append(RuntimeParameter(name, number, low, high))
        return tuple(out), tuple(runtime)

    def definitions(self, value: Any, taken: dict[str, str]) -> tuple[tuple[str, ex.Expr], ...]:
        if value is None:
            return ()
        section = self.mapping(value, "definitions")
        out = []
        for key, raw in section.items():
            where = f"definitions.{key}"
            name = self.identifier(key, where)
            if name in taken:
                raise self.fail(where, f"{name!r} is already declared as {_a(taken[name])}")
            # Only names declared before this definition are visible: no cycles possible.
            tree = self.expression(raw, where, frozenset(taken),
                                   "parameters, states, inputs and earlier definitions")
            taken[name] = "definition"
            self.expanded[name] = ex.expanded_size(tree, self.expanded)
            self.sizes[name] = tree_size(tree, self.sizes, self.variables)
            out.append((name, tree))
        return tuple(out)

    def dynamics(self, value: Any, states: tuple[str, ...], symbols: frozenset[str],
                 what: str) -> tuple[ex.Expr, ...]:
        section = self.mapping(value, "dynamics")
        for key in section:
            if key not in states:
                raise self.fail(f"dynamics.{key}", f"{key!r} is not a state (states: "
                                f"{', '.join(states)})")
        missing = [s for s in states if s not in section]
        if missing:
            raise self.fail("dynamics", f"no entry for state {missing[0]!r} (one entry per "
                            "state is required)")
        return tuple(self.expression(section[s], f"dynamics.{s}", symbols, what)
                     for s in states)

    def mass_matrix(self, value: Any, states: tuple[str, ...], symbols: frozenset[str],
                    what: str) -> MassMatrix | None:
        if value is None:
            return None
        section = self.mapping(value, "mass_matrix")
        self.keys(section, "mass_matrix", MASS_KEYS, MASS_KEYS)
        seq = self.sequence(section["states"], "mass_matrix.states")
        if not seq:
            raise self.fail("mass_matrix.states", "at least one state is required")
        chosen: list[str] = []
        for i, item in enumerate(seq):
            key = f"mass_matrix.states[{i}]"
            if not isinstance(item, str) or item not in states:
                raise self.fail(key, f"{item!r} is not a state")
            if item in chosen:
                raise self.fail(key, f"state {item!r} is listed twice")
            chosen.append(item)
        n = len(chosen)
        rows = self.sequence(section["matrix"], "mass_matrix.matrix")
        if len(rows) != n:
            raise self.fail("mass_matrix.matrix", f"expected {n} rows (one per listed state), "
                            f"got {len(rows)}")
        matrix = []
        for i, row in enumerate(rows):
            key = f"mass_matrix.matrix[{i}]"
            entries = self.sequence(row, key)
            if len(entries) != n:
                raise self.fail(key, f"expected {n} entries, got {len(entries)}")
            matrix.append(tuple(self.expression(e, f"{key}[{j}]", symbols, what)
                                for j, e in enumerate(entries)))
        return MassMatrix(tuple(chosen), tuple(matrix))

    def outputs(self, value: Any, symbols: frozenset[str], taken: dict[str, str], what: str
                ) -> tuple[tuple[tuple[str, ex.Expr], ...], tuple[tuple[str, ex.Expr], ...]]:
        """The tracked outputs and those written ``{expression: ..., track: false}``."""
        section = self.mapping(value, "outputs")
        if not section:
            raise self.fail("outputs", "at least one output is required")
        tracked: list[tuple[str, ex.Expr]] = []
        untracked: list[tuple[str, ex.Expr]] = []
        for key, raw in section.items():
            where = f"outputs.{key}"
            name = self.identifier(key, where)
            track = True
            if isinstance(raw, Mapping):
                self.keys(raw, where, OUTPUT_KEYS, ("expression",))
                if "track" in raw:
                    track = raw["track"]
                    if not isinstance(track, bool):
                        raise self.fail(f"{where}.track", f"expected true or false, got "
                                        f"{value_kind(track)}")
                raw = raw["expression"]
                where = f"{where}.expression"
            tree = self.expression(raw, where, symbols, what)
            if name in taken:
                if taken[name] not in ("state", "definition"):
                    raise self.fail(where, f"{name!r} is already declared as {_a(taken[name])}")
                if tree != ex.Name(name):
                    raise self.fail(where, f"output {name!r} has the name of a "
                                    f"{taken[name]} but a different expression")
            (tracked if track else untracked).append((name, tree))
        if not tracked:
            raise self.fail("outputs", "every output has track: false: the controller needs "
                            "at least one output to track")
        return tuple(tracked), tuple(untracked)

    def constraints(self, value: Any, states: tuple[str, ...], definitions: set[str],
                    outputs: tuple[tuple[str, ex.Expr], ...]) -> tuple[Constraint, ...]:
        if value is None:
            return ()
        section = self.mapping(value, "constraints")
        output_names = {n for n, _ in outputs}
        out = []
        for key, raw in section.items():
            where = f"constraints.{key}"
            kind: ConstraintKind
            if key in states:
                kind = "state"
            elif key in definitions:
                kind = "definition"
            elif key in output_names:
                kind = "output"
            else:
                raise self.fail(where, f"{key!r} is not a state, definition or output")
            if isinstance(raw, Mapping):
                self.keys(raw, where, SOFT_CONSTRAINT_KEYS)
                if "bounds" not in raw:
                    raise self.fail(f"{where}.bounds", "missing (the soft constraint's [min, max])")
                bound = self.bound(raw["bounds"], f"{where}.bounds")
                soft = self.soft(raw.get("soft"), f"{where}.soft")
            else:
                bound, soft = self.bound(raw, where), None
            out.append(Constraint(str(key), kind, bound, soft))
        return tuple(out)

    def soft(self, value: Any, key: str) -> SoftPenalty | None:
        if value is None:
            return None
        section = self.mapping(value, key)
        self.keys(section, key, SOFT_KEYS)
        weights = {}
        for name in SOFT_KEYS:
            if name not in section:
                raise self.fail(f"{key}.{name}", "missing (both weights are needed)")
            weight = self.number(section[name], f"{key}.{name}")
            if not math.isfinite(weight) or weight < 0.0:
                raise self.fail(f"{key}.{name}", f"weight must be finite and non-negative, "
                                f"got {section[name]!r}")
            weights[name] = weight
        if weights["linear"] == 0.0 and weights["quadratic"] == 0.0:
            raise self.fail(key, "linear and quadratic are both 0: the slack would cost "
                            "nothing and the constraint would be ignored")
        return SoftPenalty(weights["linear"], weights["quadratic"])

    def units(self, value: Any, display: Any, taken: dict[str, str]) -> Units:
        """``units``: a unit per declared name (and ``time``); ``display``: the unit tables and
        figures show a name in, converted from its unit (slmpcgen/model/units.py)."""
        of: dict[str, str] = {}
        time = DEFAULT_TIME_UNIT
        for key, raw in (self.mapping(value, "units") if value is not None else {}).items():
            where = f"units.{key}"
            text = self.unit_text(raw, where)
            if key == TIME_KEY:
                if key in taken:
                    raise self.fail(where, f"'time' is the key of the time unit and the name "
                                    f"of {_a(taken[key])}: rename the {taken[key]}")
                time = text
            elif key in taken:
                of[key] = text
            else:
                raise self.fail(where, f"{quoted(key)} is not a declared name (a parameter, "
                                "state, input, definition or output, or 'time')")
        shown = []
        for key, raw in (self.mapping(display, "display") if display is not None else {}
                         ).items():
            where = f"display.{key}"
            target = self.unit_text(raw, where)
            source = time if key == TIME_KEY else of.get(key)
            if source is None:
                if key not in taken:
                    raise self.fail(where, f"{quoted(key)} is not a declared name")
                raise self.fail(where, f"{key} has no unit to convert from: give it one in "
                                f"units (units: {{{key}: ...}})")
            try:
                factor = conversion(source, target)
            except UnitError as exc:
                raise self.fail(where, f"cannot show {key} in {target} ({source} in units): "
                                f"{exc}") from None
            shown.append((str(key), target, factor))
        return Units(time, tuple(of.items()), tuple(shown))

    def unit_text(self, value: Any, key: str) -> str:
        if not isinstance(value, str):
            raise self.fail(key, "expected a unit as text (rad, m/s, N*m), got "
                            f"{value_kind(value)}")
        try:
            return check_unit(value)
        except UnitError as exc:
            raise self.fail(key, str(exc)) from None

    def input_bounds(self, value: Any, inputs: tuple[str, ...]) -> tuple[Bound, ...]:
        bounds = {name: Bound(None, None) for name in inputs}
        if value is None:
            return tuple(bounds.values())
        section = self.mapping(value, "input_bounds")
        for key, raw in section.items():
            where = f"input_bounds.{key}"
            if key not in bounds:
                raise self.fail(where, f"{key!r} is not an input (inputs: {', '.join(inputs)})")
            bounds[key] = self.bound(raw, where)
        return tuple(bounds.values())

    def weights(self, value: Any, key: str, count: int, what: str,
                strictly_positive: bool) -> tuple[float, ...]:
        seq = self.sequence(value, key)
        if len(seq) != count:
            raise self.fail(key, f"expected {count} weights (one per {what}), got {len(seq)}")
        out = []
        for i, w in enumerate(seq):
            number = self.number(w, f"{key}[{i}]")
            if number < 0.0 or (strictly_positive and number == 0.0):
                sign = "positive" if strictly_positive else "non-negative"
                raise self.fail(f"{key}[{i}]", f"weight must be {sign}, got {w!r}")
            out.append(number)
        return tuple(out)

    def mpc(self, value: Any, ny: int, nu: int, untracked: bool = False) -> MpcSettings:
        section = self.mapping(value, "mpc")
        self.keys(section, "mpc", (*MPC_KEYS, *MPC_OPTIONAL_KEYS), MPC_KEYS)
        ts = self.positive(section["sample_time"], "mpc.sample_time")
        horizon = self.integer(section["horizon"], "mpc.horizon", 1, MAX_HORIZON)
        q = self.weights(section["output_weights"], "mpc.output_weights", ny,
                         "tracked output" if untracked else "output", False)
        # R > 0 keeps the condensed Hessian positive definite whatever the outputs see.
        r = self.weights(section["input_rate_weights"], "mpc.input_rate_weights", nu, "input",
                         True)
        mode = section.get("mode", "slmpc")
        if not isinstance(mode, str) or mode not in MODES:
            raise self.fail("mpc.mode", f"unknown mode {mode!r} (allowed: {', '.join(MODES)})")
        terminal = None if section.get("terminal_weights") is None else self.weights(
            section["terminal_weights"], "mpc.terminal_weights", ny,
            "tracked output" if untracked else "output", False)
        inputs = None if section.get("input_weights") is None else self.weights(
            section["input_weights"], "mpc.input_weights", nu, "input", False)
        sqp: dict[str, Any] = {}
        for key in ("sqp_iterations", "sqp_tolerance"):
            if key in section and mode != "sqp":
                raise self.fail(f"mpc.{key}", f"only with mode sqp (the mode is {mode!r})")
        if "sqp_iterations" in section:
            sqp["sqp_iterations"] = self.integer(section["sqp_iterations"],
                                                 "mpc.sqp_iterations", 1, MAX_SQP_ITERATIONS)
        if "sqp_tolerance" in section:
            sqp["sqp_tolerance"] = self.positive(section["sqp_tolerance"], "mpc.sqp_tolerance")
        if "integrator" in section:
            integrator = section["integrator"]
            if mode == "slmpc":
                raise self.fail("mpc.integrator", "only with modes ltv and sqp (mode slmpc "
                                "discretizes one linearization exactly, as the paper does)")
            if not isinstance(integrator, str) or integrator not in INTEGRATORS:
                raise self.fail("mpc.integrator", f"unknown integrator {integrator!r} "
                                f"(allowed: {', '.join(INTEGRATORS)})")
            sqp["integrator"] = integrator
        if "rk4_steps" in section:
            if sqp.get("integrator") != "rk4":
                raise self.fail("mpc.rk4_steps", "only with mpc.integrator: rk4")
            sqp["rk4_steps"] = self.integer(section["rk4_steps"], "mpc.rk4_steps", 1,
                                            MAX_RK4_STEPS)
        written_terminal = section.get("terminal", "none")
        if not isinstance(written_terminal, str) or written_terminal not in TERMINAL_NAMES:
            raise self.fail("mpc.terminal", f"unknown terminal cost {written_terminal!r} "
                            f"(allowed: {', '.join(TERMINAL_NAMES)}; an LQR cost computed in "
                            "the C at every step is not built, see docs/model-file.md)")
        lqr = TERMINAL_NAMES[written_terminal]
        formulation = section.get("formulation", "auto")
        if not isinstance(formulation, str) or formulation not in ("auto", *FORMULATION_KINDS):
            raise self.fail("mpc.formulation", f"unknown formulation {formulation!r} (allowed: "
                            f"auto, {', '.join(FORMULATION_KINDS)})")
        if formulation == "auto":  # chosen at build time, unless a backend decides it
            return MpcSettings(ts, horizon, q, r, mode, terminal, inputs, "condensed",
                               terminal=lqr, auto_formulation=True, **sqp)
        return MpcSettings(ts, horizon, q, r, mode, terminal, inputs,
                           cast(FormulationKind, formulation), terminal=lqr, **sqp)

    def scaling(self, value: Any, states: tuple[str, ...], inputs: tuple[str, ...]) -> Scaling:
        """``mpc.scaling``: a mapping from state and input names to their typical magnitude."""
        section = self.mapping(value, "mpc.scaling")
        scales = dict.fromkeys((*states, *inputs), 1.0)
        low, high = SCALE_RANGE
        for name, raw in section.items():
            key = f"mpc.scaling.{name}"
            if name not in scales:
                raise self.fail(key, f"{name!r} is not a state or an input (states: "
                                f"{', '.join(states)}; inputs: {', '.join(inputs)})")
            factor = self.positive(raw, key)
            if not low <= factor <= high:
                raise self.fail(key, f"a scale factor must lie in [{low:g}, {high:g}] (the "
                                f"typical magnitude of {name}), got {raw!r}")
            scales[name] = factor
        return Scaling(tuple(scales[n] for n in states), tuple(scales[n] for n in inputs))

    def solver(self, value: Any, formulation: FormulationKind = "condensed",
               written: bool = False) -> SolverSettings:
        """The solver section; without a backend, the default one of ``formulation``; a
        backend of another kind of QP than a written ``mpc.formulation`` is refused."""
        from slmpcgen.backends.registry import BACKENDS, default_backend, kinds  # import us

        default = default_backend(formulation)
        if value is None:
            return SolverSettings(backend=default)
        section = self.mapping(value, "solver")
        self.keys(section, "solver", SOLVER_KEYS)
        defaults = SolverSettings(backend=default)

        backend = section.get("backend", defaults.backend)
        if not isinstance(backend, str) or backend not in BACKENDS:
            raise self.fail("solver.backend", f"unknown backend {backend!r} (allowed: "
                            f"{', '.join(BACKENDS)})")
        served = kinds(backend)
        if written and formulation not in served:
            fits = ", ".join(b for b in BACKENDS if formulation in kinds(b))
            raise self.fail("solver.backend", f"{backend} solves the {' and '.join(served)} "
                            f"QP, but mpc.formulation is {formulation} (its backends: {fits})")
        warm_start = section.get("warm_start", defaults.warm_start)
        if not isinstance(warm_start, bool):
            raise self.fail("solver.warm_start", f"must be true or false, got {warm_start!r}")
        if "warm_start" in section and backend != "ipm" and ("backend" in section or written):
            # (with mpc.formulation auto and no backend written, auto may still choose ipm)
            raise self.fail("solver.warm_start", f"applies to backend ipm only (this one is "
                            f"{backend}: active_set hot-starts and osqp warm-starts always)")
        return SolverSettings(
            backend=backend,
            max_iter=self.integer(section.get("max_iter", defaults.max_iter),
                                  "solver.max_iter", 1, 1_000_000),
            eps_abs=self.positive(section.get("eps_abs", defaults.eps_abs), "solver.eps_abs"),
            eps_rel=self.positive(section.get("eps_rel", defaults.eps_rel), "solver.eps_rel"),
            warm_start=warm_start,
        )

    def codegen(self, value: Any) -> CodegenSettings:
        if value is None:
            return CodegenSettings()
        section = self.mapping(value, "codegen")
        self.keys(section, "codegen", CODEGEN_KEYS)
        precision = section.get("precision", CodegenSettings.precision)
        if not isinstance(precision, str) or precision not in PRECISIONS:
            raise self.fail("codegen.precision", f"unknown precision {precision!r} (allowed: "
                            f"{', '.join(PRECISIONS)})")
        runtime = section.get("runtime", [])
        if runtime is None:
            runtime = []
        items = self.sequence(runtime, "codegen.runtime")
        for i, item in enumerate(items):
            if not isinstance(item, str) or item not in RUNTIME_DATA:
                raise self.fail(f"codegen.runtime[{i}]", f"unknown runtime data {item!r} "
                                f"(allowed: {', '.join(RUNTIME_DATA)})")
        if len(set(items)) != len(items):
            raise self.fail("codegen.runtime", "an entry is listed twice")
        chosen = tuple(d for d in RUNTIME_DATA if d in items)  # a canonical order
        return CodegenSettings(precision=cast(Precision, precision), runtime=chosen)

    def simulation(self, value: Any, nx: int, nu: int,
                   parameters: tuple[tuple[str, float], ...]) -> SimulationSettings:
        zero = ex.Num(0)
        if value is None:
            return SimulationSettings((zero,) * nx, (zero,) * nu)
        section = self.mapping(value, "simulation")
        self.keys(section, "simulation", SIMULATION_KEYS)
        scope = dict(parameters)

        def vector(key: str, count: int, what: str) -> tuple[ex.Expr, ...]:
            if key not in section:
                return (zero,) * count
            seq = self.sequence(section[key], f"simulation.{key}")
            if len(seq) != count:
                raise self.fail(f"simulation.{key}", f"expected {count} values (one per "
                                f"{what}), got {len(seq)}")
            values = []
            for i, v in enumerate(seq):
                where = f"simulation.{key}[{i}]"
                tree = self.expression(v, where, frozenset(scope), "parameters")
                try:
                    number = ex.evaluate(tree, scope)
                except (ValueError, ZeroDivisionError, OverflowError) as exc:
                    raise self.fail(where, f"cannot be evaluated ({exc})") from None
                if not math.isfinite(number):
                    raise self.fail(where, f"evaluates to {number!r}, not a finite number")
                values.append(tree)
            return tuple(values)

        return SimulationSettings(vector("initial_state", nx, "state"),
                                  vector("initial_input", nu, "input"))


def _a(noun: str) -> str:
    """The noun with its indefinite article ("an input", "a state")."""
    return f"an {noun}" if noun[:1] in ("a", "e", "i", "o", "u") else f"a {noun}"
