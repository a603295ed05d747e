"""Validate a generated controller against the numpy reference, stage by stage.

This module holds the one implementation of every check: ``slmpcgen validate``, the pytest
plugin (:mod:`slmpcgen.pytest_plugin`) and slmpcgen's own test suite all call it.

The generated folder is compiled through :class:`~slmpcgen.native.loader.GeneratedController` and
each
stage of the C is compared with the reference (:mod:`slmpcgen.formulations.condensed`) at seeded
points:

============== ======================================================= =========
stage          compared                                                tolerance
============== ======================================================= =========
dynamics       ``xdot = F(x, u)``                                      1e-12
linearization  ``xdot, A_c, B_c, K_c, C_c, D_c, y_c, G_c, H_c, g_c``   1e-12
discretization ``A_d, B_d, K_d``                                       1e-11
qp             ``P, q, A, l, u`` (infinite bounds as +-1e30)           1e-10
solver         the C step's status, iterations and first input ``u_k`` 1e-6
============== ======================================================= =========

The solver stage gives the C's own QP to a solver running the generated one's algorithm (for
the ``osqp`` backend an OSQP Python solver set up like the generated one, for ``active_set``
the numpy twin; in a float build the twin in double, for the exact solution of the C's float
QP; :func:`check_solver` says why); the qp stage ties that QP to the reference's, with the C's
own constraint matrix (the active-set solver's operator, or OSQP's ``A_x``), never one rebuilt
here.

Results
    A check passes, fails, or is skipped (nothing to compare it with: a backend without a
    reference solver). A skipped check has not passed: the report then ends ``NOT
    VALIDATED`` and ``slmpcgen validate`` exits 1, as on a failure; it exits 0 only when every
    check ran and passed.

Errors
    The error of an array is ``||c - r|| / ||r||`` (Frobenius norms; ``c`` the C's array, ``r``
    the reference's); a stage passes when its worst error over arrays and points is at most its
    tolerance (:data:`TOLERANCES` gives each value's reason) and nothing else went wrong. Two
    refinements keep that meaningful:

    * an array computed as a difference is measured relative to the largest norm of it and of
      the terms it is the difference of, the size of what rounding acts on: the affine
      constants ``K_c, y_c, g_c = h - J_x x - J_u u`` (and ``K_d`` of ``A_d x + B_d u + K_d``),
      which cancel at an equilibrium or for a linear function (a linear constraint has
      ``g_c = 0`` exactly, and both sides round to a few 1e-17), ``q = Sy'Q y_free - Sy'Q r``
      (the references near the predicted outputs) and ``l, u = bounds - (g_free; u_prev)``
      (an active constraint). ``own_norms=True`` measures them against their own norms alone:
      stricter, and spurious wherever the terms cancel;
    * in ``l`` and ``u`` the infinite bounds (``+-1e30``, OSQP's infinity) must be equal
      exactly, and the norms are those of the finite bounds, so 1e30 cannot hide an error.

    The solver stage compares each entry of the first input relative to ``max(|u|, 1)``.

    An entry that is NaN in one array only counts as an infinite error; a C stage returning an
    error code, or a solver status or iteration count that differs, fails the check.

Points (:func:`sample_points`)
    Two classes, each drawn from its own stream seeded by ``(seed, class)``, so point ``i`` is
    the same whatever the number of points:

    ``box``
        States uniform in a box around the ``simulation`` initial state ``x0``: a state with a
        bound in ``constraints`` is drawn inside that bound (on the sides it has); any other
        side lies ``0.6 + 0.2 |x0_i|`` from ``x0_i`` (the central 95 % of the earlier test
        rule, normal perturbations of standard deviation ``0.3 + 0.1 |x0_i|``). Inputs are
        uniform inside their ``input_bounds``; an unbounded side lies ``1 + 0.1 |u0_j|`` from
        the initial input. The references are the outputs at the point plus normal noise of
        standard deviation 0.1.
    ``near``
        The operating region: the same draws pulled to 2 % of their distance from
        ``(x0, u0)``, the references being the outputs at ``(x0, u0)`` plus noise of 0.05:
        realistic QPs.

    The solver stage takes only points whose QP (the C's, :func:`_c_qp`) HiGHS certifies
    feasible (:func:`feasibility_margin` at least :data:`FEASIBILITY_MARGIN`), so that an
    ``err_*`` of the C step is a failure: at ``box`` points many QPs are infeasible (measured at
    seed 0, 20 per class: sea_arm 20 box and 3 near points, the VSA 11 box, vsa_chain3 5 box,
    cart-pole none). A point whose QP is not certified is pulled halfway towards ``(x0, u0)``
    (its references moving with the outputs) up to :data:`MAX_PULLS` times, then left out; the
    class's seeded stream is drawn in order until ``count`` points are found, at most
    :data:`MAX_DRAWS_PER_POINT` ``* count`` draws (fewer found: the stage fails, saying so).
    The report line gives how many were drawn and pulled.
"""

from __future__ import annotations

import re
import tempfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import osqp

from slmpcgen.backends.osqp import seeded_solver
from slmpcgen.backends.qp_dense import QpStatus, solve_qp_dual
from slmpcgen.codegen.creal import Real
from slmpcgen.codegen.emit import generate
from slmpcgen.errors import SlmpcgenError
from slmpcgen.formulations.condensed import (
    OSQP_INFTY,
    CondensedQP,
    Discretization,
    ReferenceController,
    csc_values,
    discretize,
    linearize,
)
from slmpcgen.formulations.layout import Array, QpLayout, make_layout
from slmpcgen.model.numeric import NumericModel
from slmpcgen.model.spec import ModelSpec, load_spec
from slmpcgen.model.symbolic import build_symbolic
from slmpcgen.native.loader import GeneratedController
from slmpcgen.tools.simulate import initial_conditions

STAGES: tuple[str, ...] = ("dynamics", "linearization", "discretization", "qp", "solver")
POINT_CLASSES: tuple[str, ...] = ("box", "near")
#: Points per class and seed when nothing is asked for.
DEFAULT_POINTS = 20
DEFAULT_SEED = 0

LINEARIZATION_FIELDS = ("xdot", "A_c", "B_c", "K_c", "C_c", "D_c", "y_c", "G_c", "H_c", "g_c")
DISCRETIZATION_FIELDS = ("A_d", "B_d", "K_d")
QP_FIELDS = ("P", "q", "A", "l", "u")


@dataclass(frozen=True)
class Tolerance:
    """The default tolerance of one stage and why it is that value."""

    stage: str
    value: float
    reason: str


#: Default tolerance of each stage (``--tol STAGE=VALUE`` overrides it) and its reason.
TOLERANCES: Mapping[str, Tolerance] = {t.stage: t for t in (
    Tolerance("dynamics", 1e-12,
              "the same sympy expressions evaluated in another order (CSE) and one LU of the "
              "mass matrix instead of LAPACK's: a few ulps relative to the array norm"),
    Tolerance("linearization", 1e-12,
              "the Jacobians are model functions too: the same expressions and LU in another "
              "order"),
    Tolerance("discretization", 1e-11,
              "expm by Pade 13 and squarings in C against scipy's Al-Mohy-Higham, both backward "
              "stable; the examples' augmented matrices are well conditioned (kappa < 2e3, "
              "measured): a stiffer model may need more"),
    Tolerance("qp", 1e-10,
              "sums of products of the discretization over the horizon (measured on horizons up "
              "to 40 steps)"),
    Tolerance("solver", 1e-6,
              "the same algorithm on the same QP: OSQP bitwise equal here (measured on x86-64 "
              "with gcc: 0 over 50 successive QPs of each example), the active-set C and its "
              "numpy twin to 5e-11 (another summation order); the margin is for a compiler that "
              "rounds differently from the osqp wheel (FMA, vectorization), which hundreds of "
              "ADMM iterations amplify (measured: 7e-8 from QP data 1e-14 apart)"),
)}


#: Unit roundoff of float, 2^-24.
FLOAT_UNIT_ROUNDOFF = 2.0**-24

#: The float32 build (``codegen.precision: float32``): the inputs are rounded to float
#: (u = 6.0e-8) before the C sees them and every stage runs in float, so the errors are those
#: of float arithmetic on the models' conditioning. Measured worst over the four examples at
#: 20 points per class (seed 0): dynamics 5.2e-5, linearization 5.2e-5, discretization 5.6e-5
#: (sea_arm: its mass matrix), qp 2.8e-4. The solver stage compares the C's float solution
#: with the exact one of the same QP (the C's float QP read back, solved by the numpy twin in
#: double); its tolerance is in units of ``u cond(P)`` (see its reason).
TOLERANCES_FLOAT: Mapping[str, Tolerance] = {t.stage: t for t in (
    Tolerance("dynamics", 5e-4, "float evaluation of the model at float-rounded inputs "
              "(measured <= 5.2e-5)"),
    Tolerance("linearization", 5e-4, "as dynamics (measured <= 5.2e-5)"),
    Tolerance("discretization", 5e-4, "float expm (degrees 3-7, backward error u) of float "
              "Jacobians (measured <= 5.6e-5)"),
    Tolerance("qp", 5e-3, "float sums over the horizon (measured <= 2.8e-4)"),
    Tolerance("solver", 10.0,
              "the first input's error, per point, in units of u cond_2(P) max(|u_k|, 1) "
              "(u = 2^-24): the condensed P is the QP's conditioning (1e5-1e6 on the examples), "
              "and a backward-stable float solve of a QP whose data carry errors of u "
              "perturbs its minimizer by about u cond(P) relative (first-order perturbation "
              "of the KKT system, the active set fixed); measured against the double twin on "
              "the C's float QP over the four examples at 20 feasible points per class: at "
              "most 0.33 for the active set, 1.9 for OSQP (whose eps 1e-5 is about 170 float "
              "ulps: most of its steps end at max_iter)"),
)}


def stage_tolerances(real: Real = "double") -> Mapping[str, Tolerance]:
    """The default tolerances of the generated type ``real``."""
    return TOLERANCES_FLOAT if real == "float" else TOLERANCES


class ValidationUsageError(SlmpcgenError):
    """A bad validation request: unknown stage, bad tolerance, no points, not a folder."""


@dataclass(frozen=True)
class Point:
    """One point a stage is checked at: the state, the input applied last (the linearization
    input) and the references at ``k+1..k+N`` (``N x n_y``)."""

    index: int
    x: Array
    u: Array
    preview: Array
    scale: float = 1.0  # solver stage: pulled to this fraction of its distance from (x0, u0)


@dataclass(frozen=True)
class StageCheck:
    """One stage checked at one class of points.

    ``max_abs`` is the largest absolute difference of any entry, ``max_rel`` the largest error
    as defined in the module docstring (the quantity judged against ``tolerance``);
    ``worst_point`` (the point's index, -1 when nothing was compared) and ``worst_entry`` (the
    array and entry, e.g. ``A_c[dpsi, psi]``) locate the largest ``max_rel``. ``problems`` lists
    what is wrong other than a number (a C stage that returned an error, a solver status or
    iteration count that differs); any problem fails the check. ``statuses`` holds the status of
    the C step per point (solver stage only). ``skipped`` says why nothing was checked (the
    solver stage of a backend without a reference solver here); a skipped check has not
    passed (``passed`` is False), but it has not failed either: :attr:`result` tells the three
    apart. ``drawn`` (solver stage) is how many seeded points were drawn to find the
    ``points`` whose QP HiGHS certifies feasible (0: the points given were taken as they are).
    """

    stage: str
    point_class: str
    points: int
    max_abs: float
    max_rel: float
    tolerance: float
    passed: bool
    worst_point: int
    worst_entry: str
    problems: tuple[str, ...] = ()
    statuses: tuple[str, ...] = ()
    skipped: str = ""
    drawn: int = 0
    pulled: int = 0

    def __post_init__(self) -> None:
        if self.skipped and self.passed:
            raise ValueError("a skipped check has not passed")

    @property
    def result(self) -> str:
        """``pass``, ``FAIL`` or ``skip`` (nothing checked: neither passed nor failed)."""
        return "skip" if self.skipped else "pass" if self.passed else "FAIL"

    @property
    def failed(self) -> bool:
        return not self.passed and not self.skipped

    @property
    def where(self) -> str:
        """``point 3, A_c[dpsi, psi]``, or ``-`` when nothing was compared."""
        if self.worst_point < 0:
            return "-"
        return f"point {self.worst_point}, {self.worst_entry}"


# --------------------------------------------------------------------------- tolerances


def parse_tolerances(items: Iterable[str], option: str = "--tol") -> dict[str, float]:
    """``["qp=1e-9", ...]`` -> ``{"qp": 1e-9}`` (``option`` names the items in messages).

    Raises
    ------
    ValidationUsageError
        On an item without ``=``, an unknown stage or a value that is not a finite
        non-negative number.
    """
    out: dict[str, float] = {}
    for item in items:
        stage, sep, text = item.partition("=")
        stage = stage.strip()
        if not sep:
            raise ValidationUsageError(f"{option} {item!r}: expected STAGE=VALUE "
                                       f"(stages: {', '.join(STAGES)})")
        if stage not in TOLERANCES:
            raise ValidationUsageError(f"{option} {item!r}: unknown stage {stage!r} "
                                       f"(stages: {', '.join(STAGES)})")
        try:
            value = float(text)
        except ValueError:
            raise ValidationUsageError(f"{option} {item!r}: {text.strip()!r} is not a number") \
                from None
        if not 0.0 <= value < float("inf"):
            raise ValidationUsageError(f"{option} {item!r}: a tolerance is a finite "
                                       "non-negative number")
        out[stage] = value
    return out


def tolerances(overrides: Mapping[str, float] | None = None,
               real: Real = "double") -> dict[str, float]:
    """Every stage's tolerance: the defaults of :data:`TOLERANCES` (:data:`TOLERANCES_FLOAT`
    for a float build) with ``overrides``."""
    values = {stage: t.value for stage, t in stage_tolerances(real).items()}
    for stage, value in (overrides or {}).items():
        if stage not in values:
            raise ValidationUsageError(f"unknown stage {stage!r} (stages: {', '.join(STAGES)})")
        values[stage] = value
    return values


# --------------------------------------------------------------------------- points


@dataclass(frozen=True)
class Box:
    """Where ``box`` points are drawn: ``x_lower <= x <= x_upper``, ``u_lower <= u <= u_upper``."""

    x_lower: Array
    x_upper: Array
    u_lower: Array
    u_upper: Array


def _interval(centre: float, lower: float | None, upper: float | None,
              half_width: float) -> tuple[float, float]:
    """``[lower, upper]``; a missing side ``half_width`` from ``centre`` (clipped inside)."""
    c = min(max(centre, -np.inf if lower is None else lower), np.inf if upper is None else upper)
    return (c - half_width if lower is None else lower,
            c + half_width if upper is None else upper)


def model_box(spec: ModelSpec) -> Box:
    """The box of the ``box`` points (the rule is in the module docstring)."""
    x0, u0 = initial_conditions(spec)
    bounds = {c.name: c.bound for c in spec.constraints if c.kind == "state"}
    xs = [_interval(float(x0[i]), b.lower if b else None, b.upper if b else None,
                    0.6 + 0.2 * abs(float(x0[i])))
          for i, b in enumerate(bounds.get(name) for name in spec.states)]
    us = [_interval(float(u0[j]), b.lower, b.upper, 1.0 + 0.1 * abs(float(u0[j])))
          for j, b in enumerate(spec.input_bounds)]
    return Box(np.array([lo for lo, _ in xs]), np.array([hi for _, hi in xs]),
               np.array([lo for lo, _ in us]), np.array([hi for _, hi in us]))


def sample_points(spec: ModelSpec, model: NumericModel, count: int, seed: int,
                  point_class: str) -> tuple[Point, ...]:
    """``count`` seeded points of one class, ``box`` or ``near`` (see the module docstring)."""
    if point_class not in POINT_CLASSES:
        raise ValidationUsageError(f"unknown point class {point_class!r} "
                                   f"(classes: {', '.join(POINT_CLASSES)})")
    if count < 1:
        raise ValidationUsageError(f"the number of points must be at least 1, got {count}")
    box = model_box(spec)
    x0, u0 = initial_conditions(spec)
    y0 = model.outputs(x0, u0)
    n, ny = spec.mpc.horizon, spec.ny
    rng = np.random.default_rng([seed, POINT_CLASSES.index(point_class)])
    points = []
    for i in range(count):
        x = rng.uniform(box.x_lower, box.x_upper)
        u = rng.uniform(box.u_lower, box.u_upper)
        noise = rng.normal(size=(n, ny))
        if point_class == "near":
            x, u = x0 + 0.02 * (x - x0), u0 + 0.02 * (u - u0)
            preview = np.tile(y0, (n, 1)) + 0.05 * noise
        else:
            preview = np.tile(model.outputs(x, u), (n, 1)) + 0.1 * noise
        points.append(Point(i, x, u, preview))
    return tuple(points)


# --------------------------------------------------------------------------- the subject


class Subject:
    """A compiled generated controller and the reference of the model it was built from.

    Parameters
    ----------
    spec
        The model the folder was generated from (:func:`folder_mismatch` tells).
    controller
        The generated folder, compiled.
    model
        The reference model of ``spec`` (built when omitted).
    """

    def __init__(self, spec: ModelSpec, controller: GeneratedController,
                 model: NumericModel | None = None) -> None:
        self.spec = spec
        self.c = controller
        self.model = model if model is not None else NumericModel(build_symbolic(spec))
        self.layout: QpLayout = make_layout(spec)
        self.p_mask = self.layout.p_pattern()
        self.a_mask = self.layout.a_pattern()
        self.reference = ReferenceController(spec, model=self.model)
        self.real: Real = controller.real
        sizes = (controller.nx, controller.nu, controller.ny, controller.ng, controller.horizon)
        wanted = (spec.nx, spec.nu, spec.ny, len(spec.constraints), spec.mpc.horizon)
        if controller.prefix != spec.name or sizes != wanted:
            raise ValidationUsageError(
                f"the generated controller {controller.prefix} (nx, nu, ny, ng, N = {sizes}) is "
                f"not that of the model {spec.name} ({wanted})")

    def mirror(self) -> osqp.OSQP:
        """The Python OSQP that follows this library's C solver (see :func:`check_solver`)."""
        key = self.c.c.module_name
        solver = _MIRRORS.get(key)
        if solver is None:
            solver = _MIRRORS[key] = seeded_solver(self.spec, self.model.model, self.layout)
        return solver


#: One mirror per compiled library: its C solver is one static object per loaded library,
#: whatever the number of GeneratedController objects wrapping it.
_MIRRORS: dict[str, osqp.OSQP] = {}

Labels = Callable[[tuple[int, ...]], str]
T = TypeVar("T")


def _labeller(*axes: Sequence[str]) -> Labels:
    def label(index: tuple[int, ...]) -> str:
        return ", ".join(axis[i] for axis, i in zip(axes, index))
    return label


def entry_labels(spec: ModelSpec, layout: QpLayout) -> dict[str, Labels]:
    """How entries are named: by state, input, output and constraint names; a QP variable as
    ``7 (du_2.F)``, a QP row as ``41 (dp@k+21)`` (the constraint or the input it bounds, and
    the predicted step)."""
    xs, us, ys = spec.states, spec.inputs, spec.output_names
    gs = tuple(c.name for c in spec.constraints)
    nu, ng, nb, ns = layout.nu, layout.ng, len(layout.bounded_inputs), layout.n_soft
    soft = tuple(gs[c] for c in layout.soft)
    variables = tuple(f"{i} (du_{i // nu}.{us[i % nu]})" if i < layout.n_du else
                      f"{i} (slack.{soft[i - layout.n_du]})" for i in range(layout.n_var))

    def row(r: int) -> str:
        if r < layout.n_g_rows:
            return f"{r} ({gs[r % ng]}@k+{r // ng + 1})"
        if r < layout.soft_rows:
            s = r - layout.n_g_rows
            return f"{r} ({us[layout.bounded_inputs[s % nb]]}@k+{s // nb})"
        if r < layout.slack_rows:
            s = r - layout.soft_rows
            return f"{r} ({soft[s % ns]} upper@k+{s // ns + 1})"
        return f"{r} (slack.{soft[r - layout.slack_rows]} >= 0)"

    rows = tuple(row(r) for r in range(layout.n_con))
    return {
        "xdot": _labeller(xs), "A_c": _labeller(xs, xs), "B_c": _labeller(xs, us),
        "K_c": _labeller(xs), "C_c": _labeller(ys, xs), "D_c": _labeller(ys, us),
        "y_c": _labeller(ys), "G_c": _labeller(gs, xs), "H_c": _labeller(gs, us),
        "g_c": _labeller(gs), "A_d": _labeller(xs, xs), "B_d": _labeller(xs, us),
        "K_d": _labeller(xs), "P": _labeller(variables, variables), "q": _labeller(variables),
        "A": _labeller(rows, variables), "A_product": _labeller(rows, variables),
        "l": _labeller(rows), "u": _labeller(rows),
        "u_k": _labeller(us),
    }


# --------------------------------------------------------------------------- comparisons


@dataclass
class _Worst:
    """The running maxima of one check."""

    stage: str
    point_class: str
    tolerance: float
    labels: Mapping[str, Labels]
    points: int = 0
    max_abs: float = 0.0
    max_rel: float = 0.0
    worst_point: int = -1
    worst_entry: str = ""
    problems: list[str] = field(default_factory=list)
    statuses: list[str] = field(default_factory=list)

    def _record(self, point: int, worst_abs: float, rel: float, entry: str) -> None:
        self.max_abs = max(self.max_abs, worst_abs)
        if self.worst_point < 0 or rel > self.max_rel:
            self.max_rel, self.worst_point, self.worst_entry = rel, point, entry

    def _entry(self, name: str, flat: int, shape: tuple[int, ...]) -> str:
        index = tuple(int(i) for i in np.unravel_index(flat, shape))
        return f"{name}[{self.labels[name](index)}]"

    def array(self, point: int, name: str, ours: Any, expected: Any,
              terms: Sequence[Array] = (), infinite_bounds: bool = False) -> None:
        """Compare one array of the C (``ours``) with the reference's: ``||c - r||`` relative
        to the largest norm of ``r`` and ``terms``; with ``infinite_bounds``, entries at
        ``+-1e30`` must be equal and are left out of the norm."""
        c, e = np.asarray(ours, dtype=float), np.asarray(expected, dtype=float)
        if c.shape != e.shape:
            self.problems.append(f"point {point}: {name} has the shape {c.shape}, the "
                                 f"reference's {e.shape}")
            self._record(point, float("inf"), float("inf"), name)
            return
        if e.size == 0:
            return
        same = (c == e) | (np.isnan(c) & np.isnan(e))
        diff = np.where(same, 0.0, np.abs(c - e))
        diff = np.where(np.isnan(diff), np.inf, diff)
        counted = np.abs(e) < OSQP_INFTY if infinite_bounds else np.isfinite(e)
        scale = max(float(np.linalg.norm(np.where(counted, t, 0.0))) for t in (e, *terms))
        norm = float(np.linalg.norm(diff)) if np.all(np.isfinite(diff)) else float("inf")
        rel = 0.0 if norm == 0.0 else norm / max(scale, 1e-300)
        flat = int(np.argmax(diff))
        self._record(point, float(diff.reshape(-1)[flat]), rel,
                     self._entry(name, flat, e.shape))

    def entrywise(self, point: int, name: str, ours: Array, expected: Array,
                  width: Array) -> None:
        """Compare a vector entry by entry, each relative to its ``width``."""
        diff = np.abs(np.asarray(ours, dtype=float) - expected)
        diff = np.where(np.isnan(diff), np.inf, diff)
        rel = diff / width
        k = int(np.argmax(rel))
        self._record(point, float(np.max(diff)), float(rel[k]), self._entry(name, k, rel.shape))

    def c_call(self, point: Point, action: Callable[..., T], *args: Any) -> T | None:
        """``action(*args)`` on the C; an error code returned is a problem (``None`` returned)."""
        try:
            return action(*args)
        except RuntimeError as exc:
            self.problems.append(f"point {point.index}: {exc}")
            self._record(point.index, float("inf"), float("inf"), "C error")
            return None

    def reference_call(self, point: Point, action: Callable[..., T], *args: Any) -> T | None:
        """``action(*args)`` on the reference; a singular mass matrix is a problem."""
        try:
            return action(*args)
        except np.linalg.LinAlgError:
            self.problems.append(f"point {point.index}: the reference cannot evaluate the "
                                 "model there (singular mass matrix)")
            return None

    def result(self) -> StageCheck:
        passed = self.max_rel <= self.tolerance and not self.problems
        return StageCheck(self.stage, self.point_class, self.points, self.max_abs,
                          self.max_rel, self.tolerance, passed, self.worst_point,
                          self.worst_entry, tuple(self.problems), tuple(self.statuses))


def _start(subject: Subject, stage: str, tolerance: float | None, point_class: str) -> _Worst:
    value = stage_tolerances(subject.real)[stage].value if tolerance is None else tolerance
    return _Worst(stage, point_class, value, entry_labels(subject.spec, subject.layout))


# --------------------------------------------------------------------------- the checks


def check_dynamics(subject: Subject, points: Sequence[Point], tolerance: float | None = None,
                   point_class: str = "given") -> StageCheck:
    """``<name>_dynamics`` against the reference ``F(x, u)``."""
    worst = _start(subject, "dynamics", tolerance, point_class)
    for p in points:
        expected = worst.reference_call(p, subject.model.dynamics, p.x, p.u)
        ours = worst.c_call(p, subject.c.dynamics, p.x, p.u)
        if expected is not None and ours is not None:
            worst.points += 1
            worst.array(p.index, "xdot", ours, expected)
    return worst.result()


def _affine_terms(name: str, ref: Any, x: Array, u: Array) -> tuple[Array, ...]:
    """``h, J_x x, J_u u`` of the affine constant ``name`` (``K_c``, ``y_c``, ``g_c``, ``K_d``)
    of the reference's ``ref`` at ``(x, u)``."""
    jx, ju, c = {"K_c": ("A_c", "B_c", "K_c"), "y_c": ("C_c", "D_c", "y_c"),
                 "g_c": ("G_c", "H_c", "g_c"), "K_d": ("A_d", "B_d", "K_d")}[name]
    tx, tu = getattr(ref, jx) @ x, getattr(ref, ju) @ u
    return tx + tu + getattr(ref, c), tx, tu


def check_linearization(subject: Subject, points: Sequence[Point],
                        tolerance: float | None = None, point_class: str = "given",
                        own_norms: bool = False) -> StageCheck:
    """``<name>_linearize`` at ``(x, u)`` against :func:`~slmpcgen.formulations.condensed.linearize`
    (the affine constants relative to their terms too unless ``own_norms``)."""
    worst = _start(subject, "linearization", tolerance, point_class)
    for p in points:
        expected = worst.reference_call(p, linearize, subject.model, p.x, p.u)
        ours = worst.c_call(p, subject.c.linearize, p.x, p.u)
        if expected is None or ours is None:
            continue
        worst.points += 1
        for name in LINEARIZATION_FIELDS:
            terms = () if own_norms or name not in ("K_c", "y_c", "g_c") else \
                _affine_terms(name, expected, p.x, p.u)
            worst.array(p.index, name, getattr(ours, name), getattr(expected, name), terms)
    return worst.result()


def check_discretization(subject: Subject, points: Sequence[Point],
                         tolerance: float | None = None, point_class: str = "given",
                         own_norms: bool = False) -> StageCheck:
    """``<name>_discretize`` of the C linearization at ``(x, u)`` against
    :func:`~slmpcgen.formulations.condensed.discretize` of the reference's."""
    worst = _start(subject, "discretization", tolerance, point_class)
    ts = subject.spec.mpc.sample_time

    def reference_of(p: Point) -> Discretization:
        return discretize(linearize(subject.model, p.x, p.u), ts)

    def ours_of(p: Point) -> Discretization:
        subject.c.linearize(p.x, p.u)
        return subject.c.discretize()

    for p in points:
        expected = worst.reference_call(p, reference_of, p)
        ours = worst.c_call(p, ours_of, p)
        if expected is None or ours is None:
            continue
        worst.points += 1
        for name in DISCRETIZATION_FIELDS:
            terms = () if own_norms or name != "K_d" else \
                _affine_terms(name, expected, p.x, p.u)
            worst.array(p.index, name, getattr(ours, name), getattr(expected, name), terms)
    return worst.result()


def _c_qp(subject: Subject, p: Point) -> CondensedQP:
    """The C's QP at the point: linearize, discretize and condense, as the step does, with A
    read from the C (:meth:`~slmpcgen.native.loader.GeneratedController.constraint_matrix`). For the
    ``osqp`` backend that runs the C's solve once, so the mirror (:meth:`Subject.mirror`) is
    given the same QP to follow it."""
    subject.c.linearize(p.x, p.u)
    subject.c.discretize()
    qp = subject.c.condense(p.x, p.preview, subject.p_mask, subject.a_mask)
    if subject.c.backend == "osqp" and subject.real == "double" and all(
            np.all(np.isfinite(getattr(qp, k))) for k in QP_FIELDS):
        _osqp_solve(subject, qp)
    return qp


def _qp_terms(subject: Subject, p: Point) -> tuple[CondensedQP, dict[str, tuple[Array, ...]]]:
    """The reference's QP at the point and the terms ``q``, ``l`` and ``u`` are differences of:
    ``q = Sy' Q y_free - Sy' Q r``, ``l = lower - (g_free; u_prev)``, ``u = upper - (...)``."""
    layout = subject.layout
    subject.reference.reset(p.u)
    _, _, pred, qp = subject.reference.build_qp(p.x, p.preview)
    weights = np.tile(layout.output_weights, layout.horizon)
    bounded = list(layout.bounded_inputs)
    soft_free = [pred.g_free[i * layout.ng + c] for i in range(layout.horizon)
                 for c in layout.soft]
    taken = np.concatenate([pred.g_free, np.tile(p.u[bounded], layout.horizon), soft_free,
                            np.zeros(layout.n_soft)])
    slack_zeros = np.zeros(layout.n_soft)
    return qp, {
        "q": (np.concatenate([pred.Sy.T @ (weights * pred.y_free), layout.soft_linear]),
              np.concatenate([pred.Sy.T @ (weights * p.preview.reshape(-1)), slack_zeros])),
        "l": (qp.l + taken, taken), "u": (qp.u + taken, taken),
    }


def check_qp(subject: Subject, points: Sequence[Point], tolerance: float | None = None,
             point_class: str = "given", own_norms: bool = False) -> StageCheck:
    """``<name>_condense`` after linearize and discretize at ``(x, u)`` with the point's
    references, against the reference's QP (infinite bounds compared as ``+-1e30``); ``q``,
    ``l`` and ``u`` relative to their terms too unless ``own_norms``.

    ``A`` is the C's own constraint matrix, never rebuilt in Python: for ``active_set`` the
    rows its solver's operator gives (``<name>_qp_a_row``), and also ``A_product``, the
    columns of its ``A x`` (``<name>_qp_a_product``) on the unit vectors; for ``osqp`` the CSC
    values ``A_x`` that ``<name>_solve`` hands to OSQP."""
    worst = _start(subject, "qp", tolerance, point_class)
    for p in points:
        found = worst.reference_call(p, _qp_terms, subject, p)
        ours = worst.c_call(p, _c_qp, subject, p)
        if found is None or ours is None:
            continue
        expected, terms = found
        worst.points += 1
        for name in QP_FIELDS:
            target = np.clip(getattr(expected, name), -OSQP_INFTY, OSQP_INFTY)
            worst.array(p.index, name, getattr(ours, name), target,
                        () if own_norms else terms.get(name, ()),
                        infinite_bounds=name in ("l", "u"))
        if subject.c.backend == "active_set":
            # the solver's other use of its operator, A x, on the unit vectors
            worst.array(p.index, "A_product", subject.c.constraint_product_matrix(),
                        expected.A)
    return worst.result()


#: Feasibility margin a solver-stage point's QP must have (:func:`feasibility_margin`), relative
#: to each row's scale ``max(1, |bound|)``: above HiGHS' primal feasibility tolerance (1e-7,
#: absolute) so that the certificate does not rest on HiGHS' tolerance, and above the C
#: solver's own "violated" threshold (1024 u relative: 2.3e-13 in double, 6.1e-5 in float).
FEASIBILITY_MARGIN: Mapping[Real, float] = {"double": 1e-6, "float": 1e-3}
#: Seeded points drawn per feasible point wanted at most (the solver stage's bounded search).
MAX_DRAWS_PER_POINT = 10
#: Times a solver-stage point whose QP is not certified feasible is pulled halfway towards the
#: initial condition before it is left out (to 1/64 of its distance at most).
MAX_PULLS = 6


#: Said of a C error on a certified-feasible QP where the reference solver of the same algorithm
#: fails the same way: the C is its algorithm, the QP is degenerate for it (e.g. an equality
#: constraint whose gradient vanishes at the point). Still a failure of the solver stage: the
#: controller does not solve there.
SAME_ALGORITHM_FAILS = "the same algorithm fails there too: the QP is degenerate for it"


#: Said when fewer solver-stage points than asked have a feasible QP: the model's QPs are
#: infeasible around its operating point (a failure: the controller cannot solve there).
TOO_FEW_FEASIBLE = "have a QP HiGHS certifies feasible"


def feasibility_margin(qp: CondensedQP) -> float:
    """The largest ``t <= 1`` for which some ``du`` satisfies every row of ``qp`` with the slack
    ``t max(1, |bound|)`` on each finite side (an equality row exactly), by the LP
    ``max t`` solved with HiGHS (scipy's ``linprog``). Negative: no ``du`` satisfies the rows
    (it takes loosening every side by ``|t| max(1, |bound|)``); ``-inf`` when the equality rows
    are inconsistent or HiGHS does not finish (nothing is certified then)."""
    from scipy.optimize import linprog

    A = np.asarray(qp.A, dtype=float)
    l, u = np.asarray(qp.l, dtype=float), np.asarray(qp.u, dtype=float)
    m, n = A.shape
    if m == 0:
        return 1.0
    has_l, has_u = np.abs(l) < OSQP_INFTY, np.abs(u) < OSQP_INFTY
    equal = has_l & has_u & (l == u)
    lower, upper = has_l & ~equal, has_u & ~equal
    w_l = np.maximum(1.0, np.abs(l))[lower]
    w_u = np.maximum(1.0, np.abs(u))[upper]
    a_ub = np.vstack([np.hstack([-A[lower], w_l[:, None]]), np.hstack([A[upper], w_u[:, None]])])
    b_ub = np.concatenate([-l[lower], u[upper]])
    a_eq = np.hstack([A[equal], np.zeros((int(equal.sum()), 1))]) if equal.any() else None
    b_eq = l[equal] if equal.any() else None
    cost = np.zeros(n + 1)
    cost[-1] = -1.0
    found = linprog(cost, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=b_eq,
                    bounds=[(None, None)] * n + [(None, 1.0)], method="highs")
    if found.status != 0:
        return -float("inf")
    return float(found.x[-1])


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
    solver = subject.mirror()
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
    solution must be within float rounding of it (:data:`TOLERANCES_FLOAT`)."""
    said, wanted, iterations, x = _active_set_solve(subject, qp)
    return said + " in double", wanted, iterations, x


#: The reference solver of each backend the solver stage knows.
SOLVER_REFERENCES: Mapping[str, Callable[[Subject, CondensedQP],
                                         tuple[str, str, int, Array | None]]] = {
    "osqp": _osqp_solve,
    "active_set": _active_set_solve,
}


def check_solver(subject: Subject, points: Sequence[Point], tolerance: float | None = None,
                 point_class: str = "given", count: int | None = None) -> StageCheck:
    """``<name>_step`` from ``u_prev = u`` against the same QP solved by a reference solver
    that runs the same algorithm as the generated one.

    For the ``osqp`` backend that is the mirror, an OSQP Python solver set up exactly like the
    generated one (same structure, seed data and settings,
    :func:`~slmpcgen.backends.osqp.seeded_solver`); for ``active_set`` the numpy twin of the C
    solver (:func:`~slmpcgen.backends.qp_dense.solve_qp_dual`, cold-started as after
    ``<name>_init``).
    Either is given the QP the C step solves (``<name>_condense`` after linearize and
    discretize, the code path of the step), so both must report the same status (OSQP also
    after the same number of iterations; the active set may take a few more or fewer on
    degenerate QPs, see the code), and the first inputs ``clip(u + du_0)`` agree to
    ``tolerance`` relative to ``max(|u|, 1)``. When both fail (an infeasible QP) the C discards
    the iterate and keeps the previous input, so the iterations are not compared (the
    active-set C and its twin may declare infeasibility a few iterations apart: measured on the
    two-link arm). The qp stage ties the QP to the reference's.

    Why not the reference's QP, or an independent solver: an independently started OSQP would
    only show that ADMM stopped at eps 1e-5 on an ill-conditioned QP (a few 1e-3 apart). The
    reference's QP differs from the C's by rounding (~1e-14), which hundreds of ADMM iterations
    amplify, and both OSQPs carry the step size (rho) they adapted over to the next QP, so the
    gap grows along the sequence: measured on the two-link arm, 1e-10 at the first point,
    1e-5 at the 12th and different iteration counts by the 47th. Given the C's QP, the two agree
    bitwise (measured: 50 successive QPs of every example, at both classes of points).

    Both OSQPs start each point from zero iterates and keep their adapted rho. The C solver is
    one static object per compiled library, so there is one mirror per library
    (:meth:`Subject.mirror`), given every QP validate solves with that library, in order. A C
    step run outside this module (a closed loop, say) moves the C solver on without its
    mirror: validate a library before using it for anything else. A backend without a
    reference solver here is skipped, with the reason (not a pass).

    Only points whose QP HiGHS certifies feasible are compared (the others are pulled towards
    the initial condition, or left out: see the module docstring); an ``err_*`` status of the C
    step on one of them fails the check. ``count`` is how many such points to find among
    ``points`` (default: all of them, a shortfall failing the check).

    A float build (``real == "float"``) is compared with the exact solution of the C's float
    QP (read back, so exact in double) by the numpy twin in double, cold-started. Statuses: the
    C must not return ``err_*`` (the QP is feasible, by a margin well above float's resolution);
    the active set must return ``solved`` where the twin solves (an exact method: float only
    rounds), OSQP may end at ``warn_not_solved`` (its eps 1e-5 is near float's resolution:
    measured, most cart-pole steps). Iterations are not compared (rounding decides the ties of
    degenerate QPs). The first input is judged in units of ``u cond(P) max(|u_k|, 1)``
    (:data:`TOLERANCES_FLOAT` gives why).
    """
    worst = _start(subject, "solver", tolerance, point_class)
    backend = subject.c.backend
    reference = (_float_solve if subject.real == "float" else
                 SOLVER_REFERENCES.get(backend))
    if reference is None:
        return StageCheck("solver", point_class, 0, 0.0, 0.0, worst.tolerance, False, -1, "",
                          skipped=f"the {backend!r} backend has no reference solver "
                          f"here (known: {', '.join(SOLVER_REFERENCES)})")
    wanted_count = len(points) if count is None else count
    margin = FEASIBILITY_MARGIN[subject.real]
    layout = subject.layout
    u_lower, u_upper = np.asarray(layout.u_lower), np.asarray(layout.u_upper)
    drawn = pulled = 0
    x0, u0 = initial_conditions(subject.spec)
    for drawn_point in points:
        if worst.points >= wanted_count:
            break
        drawn += 1
        for halvings in range(MAX_PULLS + 1):
            p = _pulled(subject, drawn_point, x0, u0, 0.5**halvings)
            before = len(worst.problems)
            qp = worst.c_call(p, _c_qp, subject, p)
            if qp is None or len(worst.problems) > before:
                break
            if not all(np.all(np.isfinite(getattr(qp, k))) for k in QP_FIELDS):
                worst.problems.append(f"point {p.index}: the C's QP is not finite there")
                qp = None
                break
            if feasibility_margin(qp) >= margin:
                pulled += halvings > 0
                break
            qp = None  # not certified feasible: pulled halfway to (x0, u0), or left out
        if qp is None:
            continue
        worst.c_call(p, subject.c.reset, p.u)
        said, wanted, iterations, du = reference(subject, qp)
        ours = subject.c.step(p.x, p.preview)
        worst.points += 1
        worst.statuses.append(ours.status)
        if subject.real == "float" and backend == "osqp" and wanted == "solved":
            wanted = ours.status if ours.status == "warn_not_solved" else wanted  # see below
        if ours.status.startswith("err"):
            same = (f": {SAME_ALGORITHM_FAILS}" if wanted == ours.status else "")
            worst.problems.append(f"point {p.index}: the C step returned {ours.status} on a QP "
                                  f"HiGHS certifies feasible ({said}{same})")
        elif ours.status != wanted:
            worst.problems.append(f"point {p.index}: the C step returned {ours.status}, "
                                  f"{said} ({wanted})")
        # OSQP's mirror follows the C bitwise, so its iteration count must agree. The active-set
        # twin may differ on degenerate QPs (dependent active rows at a zero multiplier: which
        # one is kept is a tie that the summation order decides; found by the property tests,
        # 1-3 iterations apart with the inputs equal to 3e-14), so there the inputs decide; in
        # float rounding decides more ties, so iterations are not compared.
        exact = backend == "osqp" and subject.real == "double"
        if exact and ours.iterations != iterations and not ours.status == wanted == "err_solver":
            worst.problems.append(f"point {p.index}: {ours.iterations} iterations in C, "
                                  f"{iterations} in {said.split(':')[0]}")
        if wanted == "err_solver" or du is None:
            expected = np.clip(p.u, u_lower, u_upper)  # nothing usable: the previous input
        else:
            expected = np.clip(p.u + du[: layout.nu], u_lower, u_upper)
        width = np.maximum(np.abs(expected), 1.0)
        if subject.real == "float":  # in units of u cond(P) (TOLERANCES_FLOAT["solver"])
            width = width * FLOAT_UNIT_ROUNDOFF * float(np.linalg.cond(qp.P))
        worst.entrywise(p.index, "u_k", ours.u, expected, width)
    if worst.points < wanted_count:
        worst.problems.append(f"only {worst.points} of the {drawn} points drawn {TOO_FEW_FEASIBLE} "
                              f"(margin {margin:g}), {wanted_count} wanted")
    check = worst.result()
    return replace(check, drawn=drawn, pulled=pulled)


def _pulled(subject: Subject, p: Point, x0: Array, u0: Array, scale: float) -> Point:
    """``p`` pulled to ``scale`` of its distance from ``(x0, u0)``; the references move with the
    outputs there (the noise drawn for ``p`` is kept)."""
    if scale == 1.0:
        return p
    x, u = x0 + scale * (p.x - x0), u0 + scale * (p.u - u0)
    shift = subject.model.outputs(x, u) - subject.model.outputs(p.x, p.u)
    return Point(p.index, x, u, p.preview + shift, scale)


#: The check of each stage.
CHECKS: Mapping[str, Callable[[Subject, Sequence[Point], float | None, str], StageCheck]] = {
    "dynamics": check_dynamics,
    "linearization": check_linearization,
    "discretization": check_discretization,
    "qp": check_qp,
    "solver": check_solver,
}


def run_check(subject: Subject, stage: str, point_class: str, count: int = DEFAULT_POINTS,
              seed: int = DEFAULT_SEED, tolerance: float | None = None) -> StageCheck:
    """One stage at ``count`` seeded points of one class (what one pytest item runs)."""
    if stage not in CHECKS:
        raise ValidationUsageError(f"unknown stage {stage!r} (stages: {', '.join(STAGES)})")
    if stage == "solver":
        # feasible QPs only: up to MAX_DRAWS_PER_POINT * count seeded points, in order
        drawn = sample_points(subject.spec, subject.model, MAX_DRAWS_PER_POINT * count, seed,
                              point_class)
        return check_solver(subject, drawn, tolerance, point_class, count)
    points = sample_points(subject.spec, subject.model, count, seed, point_class)
    return CHECKS[stage](subject, points, tolerance, point_class)


def run_all(subject: Subject, count: int = DEFAULT_POINTS, seed: int = DEFAULT_SEED,
            tol: Mapping[str, float] | None = None) -> tuple[StageCheck, ...]:
    """Every stage at both classes of points, in pipeline order."""
    values = {**tolerances(real=subject.real), **(tol or {})}
    return tuple(run_check(subject, stage, point_class, count, seed, values[stage])
                 for stage in STAGES for point_class in POINT_CLASSES)


# --------------------------------------------------------------------------- the folder


_STAMP = re.compile(r"Generated by slmpcgen (\S+) from (.+?) \(sha256 ([0-9a-f]{64})\)")


@dataclass(frozen=True)
class Stamp:
    """The model file a generated file says it was generated from."""

    file: str  # the generated file, relative to its folder
    version: str  # slmpcgen's version
    model: str  # the model file's name
    sha256: str


def folder_stamps(folder: Path) -> tuple[Stamp, ...]:
    """The stamps of the generated files at the top of ``folder`` (OSQP's carry none)."""
    stamps = []
    for path in sorted(p for p in folder.iterdir() if p.is_file()):
        with open(path, encoding="utf-8", errors="replace") as handle:
            match = _STAMP.search(handle.read(2000))
        if match is not None:
            stamps.append(Stamp(path.name, *match.groups()))
    return tuple(stamps)


@dataclass(frozen=True)
class Mismatch:
    """Why a generated folder is not the build of a model file as it is now."""

    stale: bool  # the model's own controller, generated from an earlier version of the file
    message: str


def folder_mismatch(spec: ModelSpec, folder: Path) -> Mismatch | None:
    """Why the generated ``folder`` is not the build of ``spec``'s model file as it is now, or
    ``None`` when every stamped file carries the file's sha256.

    Raises
    ------
    ValidationUsageError
        ``folder`` is missing, or holds no controller stamped by ``slmpcgen build``.
    """
    if not folder.is_dir():
        raise ValidationUsageError(f"{folder}: no such folder")
    stamps = folder_stamps(folder)
    if not any(s.file == f"{spec.name}.h" for s in stamps):
        others = sorted(s.file[:-2] for s in stamps
                        if s.file.endswith(".h") and (folder / f"{s.file[:-2]}_data.h").is_file())
        if others:
            return Mismatch(False, f"{folder} holds the controller of another model "
                            f"({', '.join(others)}), not that of {spec.name} ({spec.file})")
        raise ValidationUsageError(f"{folder}: not a folder written by slmpcgen build (no "
                                   f"{spec.name}.h stamped with a model file's sha256)")
    stale = [s for s in stamps if s.sha256 != spec.sha256]
    if not stale:
        return None
    built = ", ".join(sorted({s.sha256 for s in stale}))
    which = ("it was" if len(stale) == len(stamps) else
             f"{', '.join(s.file for s in stale)} {'was' if len(stale) == 1 else 'were'}")
    return Mismatch(True, f"{folder} is stale: {which} generated from a model file with sha256 "
                    f"{built}, but {spec.file} has sha256 {spec.sha256} now: regenerate with "
                    f"slmpcgen build {spec.file} -o {folder}")


# --------------------------------------------------------------------------- the command


@dataclass(frozen=True)
class Report:
    """What ``slmpcgen validate`` found."""

    spec: ModelSpec
    folder: str  # the folder validated, or "" when built into a temporary one
    count: int
    seed: int
    tolerances: Mapping[str, float]
    checks: tuple[StageCheck, ...]
    mismatch: Mismatch | None  # why the folder is not the model's build (nothing checked)
    real: Real = "double"  # the generated floating type (its default tolerances)

    @property
    def passed(self) -> bool:
        """Every check ran and passed (a skipped check is not a pass: exit status 1)."""
        return self.mismatch is None and bool(self.checks) and all(c.passed for c in self.checks)


def validate_model(model: str | Path, count: int = DEFAULT_POINTS, seed: int = DEFAULT_SEED,
                   generated: str | Path | None = None, tol: Sequence[str] = (),
                   real: Real | None = None) -> Report:
    """``slmpcgen validate``: build ``model`` into a temporary folder (or take the
    ``generated`` folder, which must be the build of the model file as it is now), compile it
    and run every check.

    Raises
    ------
    SlmpcgenError
        On an input error: the model file, the folder, ``tol``, the compiler.
    """
    overrides = parse_tolerances(tol)
    if count < 1:
        raise ValidationUsageError(f"--points must be at least 1, got {count}")
    spec = load_spec(model)
    numeric = NumericModel(build_symbolic(spec))
    with tempfile.TemporaryDirectory(prefix="slmpcgen-validate-") as tmp:
        if generated is None:
            folder = Path(tmp) / spec.name
            generate(spec, folder, real=real)
        else:
            folder = Path(generated)
            mismatch = folder_mismatch(spec, folder)
            if mismatch is not None:
                chosen = real or spec.codegen.real
                return Report(spec, str(folder), count, seed, tolerances(overrides, chosen), (),
                              mismatch, chosen)
        subject = Subject(spec, GeneratedController(folder, Path(tmp) / "build"), numeric)
        values = tolerances(overrides, subject.real)
        checks = run_all(subject, count, seed, values)
    return Report(spec, "" if generated is None else str(generated), count, seed, values,
                  checks, None, subject.real)


def _number(value: float) -> str:
    return f"{value:.2e}" if value != float("inf") else "inf"


def format_report(report: Report) -> str:
    """The text ``slmpcgen validate`` prints: a table of the checks, one row per stage and
    point class; a failed row names the point and the entry of its worst error, and lists its
    problems below."""
    spec = report.spec
    where = ("built into a temporary folder" if not report.folder else
             f"{report.folder}/" if report.mismatch is not None else
             f"{report.folder}/ (stamped with the model file's sha256)")
    lines = [f"validate {spec.name}: {spec.file} (sha256 {spec.sha256[:16]})",
             f"generated C: {where}"]
    if report.mismatch is not None:
        label = "STALE" if report.mismatch.stale else "WRONG FOLDER"
        return "\n".join([*lines, "", f"{label}: {report.mismatch.message}", "",
                          "FAILED: the folder is not the build of this model file (nothing "
                          "checked)"])
    lines += [f"points: {report.count} per class, seed {report.seed} (box: the model's box, "
              "near: the operating region)", "",
              f"{'stage':<16}{'class':<7}{'points':>6}{'worst abs':>11}{'worst rel':>11}"
              f"{'tolerance':>11}  result"]
    for c in report.checks:
        notes = [] if c.passed else [c.where]
        if c.stage == "solver" and c.drawn:
            notes.append(f"HiGHS-feasible QPs: {c.points} of {c.drawn} drawn"
                         + (f", {c.pulled} pulled towards x0" if c.pulled else ""))
        if c.stage == "solver" and c.statuses:
            counts = ", ".join(f"{s} {c.statuses.count(s)}" for s in sorted(set(c.statuses)))
            notes.append(f"C step: {counts}")
        note = "; ".join(notes)
        if c.skipped:
            lines.append(f"{c.stage:<16}{c.point_class:<7}{'-':>6}{'-':>11}{'-':>11}"
                         f"{c.tolerance:>11g}  skip   {c.skipped}")
            continue
        lines.append(f"{c.stage:<16}{c.point_class:<7}{c.points:>6}{_number(c.max_abs):>11}"
                     f"{_number(c.max_rel):>11}{c.tolerance:>11g}  "
                     f"{c.result:<6} {note}".rstrip())
        shown = c.problems[:5]
        lines += [f"    {problem}" for problem in shown]
        if len(c.problems) > len(shown):
            lines.append(f"    ... and {len(c.problems) - len(shown)} more")
    defaults = stage_tolerances(report.real)
    changed = [f"{s}={v:g}" for s, v in report.tolerances.items() if v != defaults[s].value]
    if changed:
        lines.append(f"tolerances changed: {', '.join(changed)}")
    failed = [c for c in report.checks if c.failed]
    skipped = [c for c in report.checks if c.skipped]
    passed = len(report.checks) - len(failed) - len(skipped)
    lines.append("")
    if failed:
        lines.append(f"FAILED: {len(failed)} of {len(report.checks)} checks: "
                     + ", ".join(f"{c.stage} ({c.point_class})" for c in failed)
                     + (f"; {len(skipped)} skipped" if skipped else ""))
    elif skipped:
        lines.append(f"NOT VALIDATED: {len(skipped)} of {len(report.checks)} checks skipped "
                     "(not checked, so not passed): "
                     + ", ".join(f"{c.stage} ({c.point_class})" for c in skipped)
                     + f"; the other {passed} passed")
    else:
        lines.append(f"all {passed} checks passed")
    return "\n".join(lines)
